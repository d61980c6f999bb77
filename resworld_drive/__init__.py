"""Closed-loop driving of the served planner in the synthetic world (``resworld drive``).

The ego is simulated (kinematic bicycle, a tracking controller at 10 Hz), its cameras
rendered from the simulated pose, and every replanning step is one frame sent to the
service, built the way the SDK builds one. Plans are scored the way NAVSIM (PDM score)
and Bench2Drive (driving score) score planners; see ``docs/driving.md``.
"""
