"""Tools around the service, not part of its runtime: the HTTP benchmark, the soak, the demo map and
`prfusion serve`'s ``--demo`` mode. They may use every layer, the generator included.
"""
