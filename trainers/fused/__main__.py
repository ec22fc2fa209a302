"""`python -m trainers.fused`: compile the fused engine once (or load it from numba's cache)."""

from trainers.fused import warm_up

print(f"fused engine ready ({warm_up():.1f} s: compiled, or loaded from numba's cache)")
