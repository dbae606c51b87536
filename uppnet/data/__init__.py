"""Data: a simulated LiDAR world in KITTI layout, a KITTI reader and the KITTI-UPP pair builder."""
