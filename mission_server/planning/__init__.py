"""Planning a scenario: scenario files (scenario), the full-horizon planner and horizon search
(planner), the independent check of a plan (verification), the receding-horizon planner
(receding), and the figures (plotting).
"""
