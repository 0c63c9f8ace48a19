"""Planning with a world model: CEM (Algorithm 1) and a gradient planner, the goal cost with the sparse MPC cost
mask (Eq. 4), and the closed-loop MPC evaluator used by plan.py and the training callback."""

from ddpwm.planning.cem import CEMPlanner, GradientPlanner, PlanResult
from ddpwm.planning.cost import cost_mask, goal_cost
from ddpwm.planning.mpc import EncodedModel, MPCEvaluator, rollout_cost, sample_instance

__all__ = ["CEMPlanner", "EncodedModel", "GradientPlanner", "MPCEvaluator", "PlanResult", "cost_mask", "goal_cost",
           "rollout_cost", "sample_instance"]
