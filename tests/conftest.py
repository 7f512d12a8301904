"""Hypothesis profiles: `ci` (the default) is derandomised and small, so every run checks the
same examples; `dev` (HYPOTHESIS_PROFILE=dev) draws new, more examples on every run."""
import os

from hypothesis import HealthCheck, settings

settings.register_profile("ci", derandomize=True, max_examples=25, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("dev", max_examples=50, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
