"""marlrefine: counterexample-guided refinement of cooperative MARL policies.

Implements "Counterexample-Guided Policy Refinement in Multi-Agent
Reinforcement Learning" (AAMAS 2023): falsify a trained MAPPO policy against
local, mutual and global safety specs, then refine it minimally.
"""

__version__ = "0.1.0"

