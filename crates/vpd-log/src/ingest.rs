//! Ingest adapters (image folders, radar CSV, calibration, ROS 2 bags).
