"""Figures (matplotlib, Agg backend). They take results and compute nothing new."""

import matplotlib

matplotlib.use("Agg")
