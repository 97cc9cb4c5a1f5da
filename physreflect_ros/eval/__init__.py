"""Evaluation of the variants on the five tasks: jobs, resumable runner, statistics, report and figures.

Plain modules (no rclpy at import time); `physreflect eval` is the command line (cli/eval.py).
"""
