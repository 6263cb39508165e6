"""Brittle bonds at level 0 (issue 23 section 1): a critical stretch, bonds removed from K^0, and a
quasi-static crack grown by load increments.

* `criteria.py`: the critical stretch s0 of the prototype microelastic brittle (PMB) law, given or
  from a critical energy release rate G0 (Silling & Askari 2005 in 3D, Ha & Bobaru 2010 in 2D), in
  the micromodulus convention of model/materials.py; the laws without a bond-stretch criterion
  (LPS, diffusion) refused with the reason.
* `bondset.py`: `BondSet`, the scene's bonds with an intact mask; stretches of a displacement;
  `remove` returns the change of K^0 as rank-one terms (`BondChange`), which a coarse level can
  apply as a low-rank update.
* `quasistatic.py`: proportional load increments at level 0, each solved, bonds above s0 broken by
  a stated deterministic rule and the increment re-solved until none is, until the body separates.
"""
