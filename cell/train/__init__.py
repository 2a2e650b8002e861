"""Training of the intersection detector shipped as `perception/models/intersections.onnx`.

`cell.train.data` renders and caches the training set and does the augmentation and target
encoding (numpy and OpenCV only, no torch); `cell.train.model` and `cell.train.trainer`
hold the network, loss, training loop and ONNX export, and are imported only by the
`rebar-cell train-detector` command because torch is the optional `train` extra.
"""
