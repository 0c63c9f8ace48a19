"""Planning with a world model: CEM (Algorithm 1) and a gradient planner (``cem``), the goal cost with the sparse
MPC cost mask (Eq. 4, ``cost``), and the closed-loop MPC evaluation used by plan.py and the training callback:
its settings (``config.EvalConfig``), seeded instances (``instances``), action/proprio scaling (``normalize``),
the planner's objective (``rollout``), the loop (``evaluator.MPCEvaluator``), checkpoints (``evaluate``),
videos (``video``), and the planner's executed episodes replayed into a training dataset (``aggregate``)."""

from ddpwm.planning.cem import CEMPlanner, GradientPlanner, PlanResult
from ddpwm.planning.config import CostMask, EvalConfig
from ddpwm.planning.cost import cost_mask, goal_cost
from ddpwm.planning.evaluator import MPCEvaluator
from ddpwm.planning.instances import sample_instance
from ddpwm.planning.rollout import rollout_cost

__all__ = ["CEMPlanner", "CostMask", "EvalConfig", "GradientPlanner", "MPCEvaluator", "PlanResult", "cost_mask",
           "goal_cost", "rollout_cost", "sample_instance"]
