"""Rig calibration: boards, detection, stereo, rectification, hand-eye, files and report.

Modules: `targets` (board configs, printing), `detect` (corners, rejections, coverage),
`inputs` (image folders, tracker logs), `stereo`, `rectify` (`Rectifier`), `handeye`,
`files` (OpenCV/ROS YAML), `report`, `sim` (simulated sessions with truth), `commands` (CLI).
"""
