"""BRDPN, the model library: the physics predictor, the belief regulator, their training
and evaluation. Start at `brdpn.api.BRDPN` (``BRDPN.load("default-mixed")``); docs/MODEL.md
describes the API, the files and the shipped models."""
