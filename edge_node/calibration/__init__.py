"""Camera calibration for real ceiling nodes (`sapcope calibrate ...`).

- `intrinsics`: K and distortion from ChArUco board images (OpenCV aruco);
- `extrinsics`: the mounting pose from ArUco floor markers at surveyed positions (solvePnP);
- `site_text`: camera blocks as site TOML, merged into a site file in place.
"""
