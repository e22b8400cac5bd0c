import os

os.environ.setdefault("JAXSUSP_QUICK", "1")
os.environ.setdefault("MPLBACKEND", "Agg")

import jaxsusp  # noqa: E402,F401  (enables float64 before any test builds arrays)
