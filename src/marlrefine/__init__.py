"""marlrefine: counterexample-guided refinement of cooperative MARL policies.

Implements "Counterexample-Guided Policy Refinement in Multi-Agent
Reinforcement Learning" (AAMAS 2023): falsify a trained MAPPO policy against
local, mutual and global safety specs, then refine it minimally.
"""

__version__ = "0.1.0"

# first, before torch or numpy is imported: their AVX2 code paths on every x86 machine
from marlrefine.numerics import pin_environment as _pin_environment  # noqa: E402

_pin_environment()

