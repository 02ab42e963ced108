import os

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("VALVEJAX_CACHE_DIR", "off")  # tests calling cli.main leave no compilation cache behind

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
