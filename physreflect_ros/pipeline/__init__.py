"""The pipeline that rebuilds every committed model and result (`physreflect reproduce`).

params/pipeline.yaml declares the stages (command, inputs, parameter files, outputs); spec.py reads
it, hashing.py gives content hashes, plan.py decides which stages are stale and why, run.py runs
them and records params/pipeline.lock.json, which ties each output to the hashes that made it.
No rclpy, no torch: the stages are `physreflect` commands run as subprocesses.
"""
