"""What a run produces besides its run directory: the rerun recording (recording), the HTML report
(report.py), the PLUS sequence file (sequence.py), calibration exports (export.py), OpenIGTLink streaming
(igtl.py) and the fan-out of live consumers (fanout.py)."""
