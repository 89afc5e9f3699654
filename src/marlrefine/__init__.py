"""marlrefine: counterexample-guided refinement of cooperative MARL policies.

Implements "Counterexample-Guided Policy Refinement in Multi-Agent
Reinforcement Learning" (AAMAS 2023): falsify a trained MAPPO policy against
local, mutual and global safety specs, then refine it minimally.
"""

__version__ = "0.1.0"



def __getattr__(name: str):
    """``marlrefine.falsify``, imported on first use: the falsifiers' package, which can be called
    as ``marlrefine.falsify(policy, env, specs, ...)`` (:func:`marlrefine.blackbox.falsify`)."""
    if name == "falsify":
        import importlib
        return importlib.import_module("marlrefine.falsify")
    raise AttributeError(f"module 'marlrefine' has no attribute '{name}'")
