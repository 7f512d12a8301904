"""Hypothesis profiles, and the task tests' envs fixture. `ci` (the default profile) is
derandomised and small, so every run checks the same examples; `dev` (HYPOTHESIS_PROFILE=dev)
draws new, more examples on every run."""
import os

import pytest
from hypothesis import HealthCheck, settings

settings.register_profile("ci", derandomize=True, max_examples=25, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("dev", max_examples=50, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture(scope="module")
def envs():
    """envs(name): one fast env per task (16 px, no supervision views: rendering is not under
    test), shared by the tests of a module (reset gives a fresh world)."""
    import tasks
    made = {}

    def get(name):
        if name not in made:
            made[name] = tasks.make(name, image_size=16, n_views=0)
        return made[name]

    yield get
    for env in made.values():
        env.close()
