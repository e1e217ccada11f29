"""Exporting the trained nets to ONNX for `inference.runtime` (`arthromap export`).

- `graphs`: the torch wrappers with the runtime contract's plain tensor inputs and outputs;
- `parity`: the frames and figures of the ONNX-against-torch check;
- `onnx_export`: checkpoint → checked, parity-tested model files with metadata.
"""
