"""ftdo-jax: a differentiable, batched JAX simulator of the fixed-time
disturbance-observer controller of Zhang et al., Processes 12, 93 (2024).

Importing this package never changes JAX's global configuration; turn on
float64 yourself (``jax.config.update("jax_enable_x64", True)``) if you want it.
"""

from ftdo_jax._pytree import as_arrays
from ftdo_jax.arm import (
    TwoLinkArm,
    coriolis_matrix,
    forward_dynamics,
    gravity_vector,
    jacobian,
    kinetic_energy,
    mass_matrix,
    potential_energy,
)
from ftdo_jax.bounds import Bounds, fixed_time_bounds
from ftdo_jax.closed_loop import LoopArgs, LoopOutputs, LoopState, make_vector_field
from ftdo_jax.controllers import (
    CONTROLLERS,
    Controller,
    PDGains,
    get_controller,
    register_controller,
)
from ftdo_jax.disturbance import (
    ConstantForce,
    MultiSineForce,
    NoForce,
    SinusoidForce,
    lumped_uncertainty,
)
from ftdo_jax.errors import ConfigError, DivergedError
from ftdo_jax.gains import Gains, gains_from_dict, gains_to_dict, validate_gains
from ftdo_jax.integrate import (
    FINAL_STATE,
    Recorder,
    Rollout,
    Sample,
    rk4_step,
    rollout,
    trajectory_recorder,
)
from ftdo_jax.metrics import Metrics, convergence_time, trajectory_metrics
from ftdo_jax.planar import PlanarArm
from ftdo_jax.powers import DEFAULT_EPS, sig, sig_powers
from ftdo_jax.reference import SinusoidReference, reference_derivatives
from ftdo_jax.simulate import Trajectory, simulate
from ftdo_jax.spatial import SpatialArm, load_arm
from ftdo_jax.stability import max_stable_dt

__version__ = "0.1.0"

__all__ = [
    "FINAL_STATE", "Recorder", "Rollout", "Sample", "as_arrays", "trajectory_recorder",
    "Bounds", "CONTROLLERS", "ConfigError", "ConstantForce", "Controller", "DEFAULT_EPS",
    "DivergedError", "Gains", "LoopArgs", "LoopOutputs", "LoopState", "Metrics",
    "MultiSineForce", "NoForce", "PDGains", "PlanarArm", "SinusoidForce", "SpatialArm", "SinusoidReference", "Trajectory",
    "TwoLinkArm", "convergence_time", "coriolis_matrix", "fixed_time_bounds", "forward_dynamics",
    "gains_from_dict", "gains_to_dict", "get_controller", "gravity_vector", "jacobian",
    "kinetic_energy", "load_arm", "lumped_uncertainty", "make_vector_field", "mass_matrix", "max_stable_dt",
    "potential_energy", "reference_derivatives", "register_controller", "rk4_step", "rollout",
    "sig", "sig_powers", "simulate", "trajectory_metrics", "validate_gains",
]

import os as _os

# Installed, the repository's tune/ and experiments/ folders are the subpackages
# ftdo_jax.tune and ftdo_jax.experiments (pyproject.toml's package-dir). Imported
# from a source checkout (``python -m ftdo_jax`` in the repository), they sit
# beside this folder: look for them there too.
_root = _os.path.dirname(_os.path.dirname(_os.path.abspath(__file__)))
if _os.path.isfile(_os.path.join(_root, "pyproject.toml")) and all(
        _os.path.isfile(_os.path.join(_root, _d, "__init__.py")) for _d in ("tune", "experiments")):
    __path__.append(_root)  # noqa: F821  (a package's __path__)
