"""On-board descriptor extraction for vehicles: numpy, OpenCV and onnxruntime only, never torch.

``Extractor(DIR)`` loads what ``prfusion export onnx --out DIR`` wrote (model.onnx + preprocess.json);
``Extractor.descriptor(image_rgb, points_xyzi)`` returns the frame's descriptor, the same as the
server's ``/v1/descriptors`` (to float tolerance), to send with ``POST /v1/query/descriptor``.
Preprocessing is the server's own code (model/preprocess.py, which is torch-free).
"""

from onboard.extractor import Extractor

__all__ = ["Extractor"]
