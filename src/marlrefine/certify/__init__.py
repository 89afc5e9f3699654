"""Certification: how often a policy violates each spec when the initial conditions are drawn
uniformly from the parameter box, with 95 % intervals (exact enumeration, plain Monte Carlo,
or cross-entropy importance sampling; ``marlrefine certify``)."""
