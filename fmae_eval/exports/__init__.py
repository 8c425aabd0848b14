"""What leaves fmae (MCAP for Foxglove, Parquet folders, AV2 submissions) and the forecasts that come back in (submissions, ROS 2 predictions)."""
