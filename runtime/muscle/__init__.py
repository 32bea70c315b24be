"""Muscle structure (thesis 4.2-4.3): meshes with compartments, mechanical fibres grown through
them, motor units with their sizes, fibre types and territories, from a TOML configuration.

    from myoforge.runtime.muscle import build_muscle, write_outputs
    s = build_muscle("docs/muscle_ta.toml")
    write_outputs(s, "out/", plot_units=[1, 5, 10])
"""
from .config import ConfigError, MuscleConfig, MuscleStructure, build_muscle
from .fibres import FibreGrowthError, Fibres, grow_fibres
from .geometry import Compartment, MuscleMesh, TAParameters, muscle_from_file, tibialis_anterior_mesh
from .motor_units import (MotorUnits, Weighting, assign_motor_units, eq_4_11, exponential_sizes, geometric_mu1,
                          motor_unit_sizes, slow_unit_count)
from .report import plot_motor_units, statistics, write_fibres_vtu, write_outputs

__all__ = ["ConfigError", "MuscleConfig", "MuscleStructure", "build_muscle", "FibreGrowthError", "Fibres",
           "grow_fibres", "Compartment", "MuscleMesh", "TAParameters", "muscle_from_file", "tibialis_anterior_mesh",
           "MotorUnits", "Weighting", "assign_motor_units", "eq_4_11", "exponential_sizes", "geometric_mu1",
           "motor_unit_sizes", "slow_unit_count", "plot_motor_units", "statistics", "write_fibres_vtu",
           "write_outputs"]
