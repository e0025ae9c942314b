"""Static path planning for Integrated Decision and Control: scenario model, cubic Bezier candidate paths, path
queries and the planner node."""
