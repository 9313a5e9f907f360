"""Constants of robust statistics shared by the modules that estimate scales from medians.

Pure; no I/O.
"""

from __future__ import annotations

#: Consistency factor of the median absolute deviation for a normal distribution: ``sigma = MAD_TO_SIGMA *
#: median(|x - median(x)|)``; ``1 / Phi^-1(3/4)``, to the four decimals the estimates use.
MAD_TO_SIGMA = 1.4826
