"""hardware: the robot of §6.1 (docs/architecture.md §7).

interfaces.py (Protocols, readings, errors), safety.py (limits, watchdog, freshness),
recording.py (session files), pipeline.py (the jitted search step and grasp planner),
backends.py (live and replayed device calls), runner.py (the loop), session.py (`rfusion run`
and `rfusion replay`), sim.py (stand-ins backed by envs), cli.py (the commands), calibrate.py
(hand-eye), and the drivers ur5e.py, robotiq.py, realsense.py, llrp_ranger.py,
bladerf_ranger.py (ranging.py).
"""
