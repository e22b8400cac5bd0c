"""jaxsusp: differentiable simulation of vehicle active suspensions and lateral dynamics."""
import jax as _jax

# Control design and its checks need float64; f32 is requested explicitly where it pays
# (benchmarks, large Monte-Carlo runs).
_jax.config.update("jax_enable_x64", True)

__version__ = "0.1.0"
