"""Example models for `roilqr run pkg.module:ClassName` (not installed with the package; run from the repository
root)."""
