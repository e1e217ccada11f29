"""The live pipeline (`arthromap live`): devices to labelled 3D maps in real time."""
