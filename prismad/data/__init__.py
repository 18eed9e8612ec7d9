"""The embedded synthetic multi-camera driving world (PrismAD's default dataset).

Modules:
- :mod:`cameras`: the six-camera nuScenes-like rig (intrinsics, camera2ego).
- :mod:`preprocess`: the one resize/crop function shared by datasets and the server.
- :mod:`world`: road networks, agents, traffic rules and the 10 Hz simulation.
- :mod:`render`: a numpy + OpenCV rasteriser of the six views.
- :mod:`groundtruth`: per-frame ground truth in the ego frame.
- :mod:`dataset`: the PyTorch datasets, the on-disk cache and the sequence samplers.
- :mod:`sim`: the stepping API for closed loop.
"""
