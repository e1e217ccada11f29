"""Rig calibration: boards, detection, stereo, rectification, hand-eye, outputs and report.

Modules: `targets` (board configs, printing), `detect` (corners, rejections, coverage),
`inputs` (image folders, tracker logs), `stereo`, `rectify` (`Rectifier`), `handeye`,
`outputs` (atomic output folders), `report`, `sim` (simulated sessions with truth), `commands`
(CLI). The calibration files themselves (stereo.yaml, handeye.yaml, ...) are
`capture.calib_files`'.
"""
