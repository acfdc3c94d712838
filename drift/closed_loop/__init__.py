"""Closed loop (issue 18): planners drive a scene's ego in its re-simulated SUMO run.

``provenance.py`` re-runs a cached scene's simulation exactly as its build did and finds its
ego; ``sumo_run.py`` keeps it live (``LiveSim``); ``observe.py`` makes the planner's scene and
camera frames from the live state; ``planners.py`` puts agents, live PDM-Closed, the logged
human and checkpoints behind one call; ``track.py`` tracks a plan with the scorer's LQR and
kinematic bicycle; ``episode.py`` runs one episode (reactive or log-replay); ``metrics.py``
scores it (NAVSIM's rules over the episode, nuPlan's closed-loop score); ``run.py`` is
drift-sim's library function (every scene, resumable, aggregated); ``figures.py`` draws
episodes as BEV strips and GIFs (drift-sim --figures). docs/closed_loop.md.
"""
