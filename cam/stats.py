"""Statistical constants shared by the measurement models of several packages."""

from __future__ import annotations

__all__ = ["CHI3_95"]

# 95 % quantile of the chi distribution with 3 degrees of freedom: the 3-D length of an
# isotropic Gaussian error of sigma 1 per axis stays below it 95 % of the time, so an MPE
# stated as a 95 % bound B gives sigma = B / CHI3_95 per axis.
CHI3_95 = 2.7955
