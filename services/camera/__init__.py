"""camera service: the simulated stereo scene (``simulation/``, a simulator, named as such) or two
real OpenCV streams (``sources.py``), published as JPEG frames at a steady rate, with the cell's
calibration served as a queryable and, for the simulator only, the ground truth on its own key.

``python -m services.camera [--backend sim|devices|files] ...`` (settings: ``config.py``)."""
