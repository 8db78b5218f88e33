"""Fast plans given to the solver as complete hints: the task-by-task first plans (staged), the hint
completed from a trajectory (hints), the car's guide (car_guide), and the improvement of a plan by its
obstacle sides (side_search)."""
