"""Running the exported nets with onnxruntime, numpy in and out (no torch here).

- `contract`: what an arthromap ONNX model is (tensors, metadata), shared with the export;
- `sessions`: onnxruntime sessions set up for a few shared cores (or CUDA when present);
- `models`: loading a model file and checking it before use (`load_net`, `check_rig`);
- `inputs`: camera images → graph inputs;
- `frame_nets`: `FrameNets`, depth + segmentation + relative pose per frame → `Prediction`.

Import the submodules directly (``from inference.runtime.frame_nets import FrameNets``).
"""
