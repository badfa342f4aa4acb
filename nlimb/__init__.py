"""nlimb: co-design of legged robot bodies and a universal controller (N-LIMB).

The package maps the repository's folders onto one namespace:
``nlimb.grammar`` (designs, no simulator), ``nlimb.engine`` (packed model, Warp simulation,
export), ``nlimb.kernels`` (Warp kernels over plain arrays) and ``nlimb.learn`` (torch learner).
"""

__version__ = "0.1.0"
