"""A model that gates queries only (config gate_queries_only) describes an enrolled frame otherwise than
the same frame as a query; the service must say which each frame is, through its worker processes too."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from client import PRFusionClient
from model.checkpoint import build_model, save_checkpoint
from model.config import load_config
from model.embedder import Embedder
from sensordata.rigs import SYNTHTOWN_CALIBRATION
from service.app import create_app
from tests.helpers.frames import encoded_frame, synthetic_frame
from tests.helpers.service import TINY_MODEL, TOKENS, LiveServer, make_settings

QUERIES_ONLY = {
    **TINY_MODEL,
    "missing_sensor_path": True,
    "camera_block": True,
    "block_gate": True,
    "gate_queries_only": True,
    "block_weights": {"f_gfm": 0.5, "2d": 1.0, "3d": 1.0, "cam": 1.0},
}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    path = tmp_path_factory.mktemp("queries-only") / "tiny-queries-only.pt"
    torch.manual_seed(3)
    config = load_config("prfusion++", QUERIES_ONLY)
    model = build_model(config)
    with torch.no_grad():  # an untrained gate outputs 1 everywhere: skew it so queries differ from the map
        model.block_gate.mlp[2].bias.copy_(torch.tensor([1.5, -1.0, 0.5, -2.0]))
    save_checkpoint(path, model, config, {"trained": False})
    return path


@pytest.mark.parametrize("processes", [True, False])
def test_an_enrolled_frame_is_described_as_the_map_and_a_query_as_a_query(checkpoint, tmp_path, processes):
    seed = 2100
    settings = make_settings(tmp_path / "var", checkpoint, inference_processes=processes)
    server = LiveServer(create_app(settings)).start()
    try:
        with PRFusionClient(server.url, TOKENS["operator"]) as client:
            client.enroll(*encoded_frame(seed), {"place_id": "p", "section": "s", "x": 0.0, "y": 0.0})
            hit = client.query(*encoded_frame(seed), k=1)["results"][0]
            described = client.descriptor(*encoded_frame(seed))
    finally:
        server.stop()
    embedder = Embedder.load(checkpoint)
    image, points = synthetic_frame(seed)
    as_map = embedder.embed([image], [points], [SYNTHTOWN_CALIBRATION], is_map=True)[0]
    as_query = embedder.embed([image], [points], [SYNTHTOWN_CALIBRATION])[0]
    assert np.allclose(described, as_query, atol=1e-4)
    assert hit["place_id"] == "p"
    assert hit["distance"] == pytest.approx(float(np.linalg.norm(as_map - as_query)), abs=1e-3)
    assert hit["distance"] > 0.01  # a model whose map frames do not differ finds the frame at distance 0
