"""The protocol: the plan (plan.py), the acquisition loop (loop.py), the run directory (dataset.py), the rig's
interfaces (backends.py), the physical arm over ur_rtde (hardware.py, rtde_worker.py) and the evaluation of a run
(evaluation.py). The rig itself is built by the composition root, :mod:`mapcal.cli.rig`."""
