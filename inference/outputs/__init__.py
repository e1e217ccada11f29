"""Live outputs for the lab's own tools, watching a live run off its main path
(`inference.live.pipeline.LiveOutput`): OpenIGTLink for 3D Slicer and PLUS
(`inference.outputs.igtl`, on the lab's OpenIGTLink server `hw.igtl`; the live run's messages
in `inference.outputs.igtl_messages`) and a live 3D view through the rerun SDK
(`inference.outputs.viewer`, the optional extra ``.[viewer]``). `inference.outputs.address`
reads their ``[HOST:]PORT``: 127.0.0.1 unless a host is given. Each hook returns at once; each
output sends or logs from a thread of its own.
"""
