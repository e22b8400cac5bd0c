"""Notebooks run as tests (nbmake) on small batches unless asked otherwise: their kernels
inherit this environment. ``JAXSUSP_QUICK=0 python -m pytest notebooks`` runs them at full
size."""
import os

os.environ.setdefault("JAXSUSP_QUICK", "1")
os.environ.setdefault("MPLBACKEND", "Agg")
