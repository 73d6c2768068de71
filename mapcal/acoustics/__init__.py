"""Channel data and what is read from it: the NPZ channel-data format (channel_data.py), the active-point
segmentation (segmentation) and the midplane search (midplane.py). Above the calibration math; knows nothing of
the simulation, the outputs or the command line."""
