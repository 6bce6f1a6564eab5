"""The paper's cooperative learning controller: pure numerics, no bus, no FMU.

Parts: trajectory (references, chained reference), kinematics (transform (10), BLF laws
(22)-(25)), rbf (lattice Gaussian network), adaptive (control law (37), weight law (39)/(40),
beta law, static controller (58) via learn=False), knowledge (42), oracle (true f, metrics only).
"""
from .adaptive import TEL_SIZE, AdaptiveController, BarrierViolation
from .kinematics import chained_state, chained_velocity, initial_error_ratios, pose_from_chained
from .knowledge import Knowledge, KnowledgeAccumulator, KnowledgeError, load_knowledge, save_knowledge
from .params import ControllerParams, RBFSpec
from .rbf import RBFNetwork
from .trajectory import Ellipse, FunctionTrajectory, Trajectory, make_trajectory

__all__ = ["AdaptiveController", "BarrierViolation", "ControllerParams", "Ellipse", "FunctionTrajectory",
           "Knowledge", "KnowledgeAccumulator", "KnowledgeError", "RBFNetwork", "RBFSpec", "TEL_SIZE",
           "Trajectory", "chained_state", "chained_velocity", "initial_error_ratios", "load_knowledge",
           "make_trajectory", "pose_from_chained", "save_knowledge"]
