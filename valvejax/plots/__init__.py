"""Figures (matplotlib, Agg backend). They take results and compute nothing new."""

import matplotlib

matplotlib.use("Agg")


def save_figure(fig, path, dpi=110):
    """Save `fig` to `path` (creating its folder) and close it."""
    import os

    import matplotlib.pyplot as plt

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
