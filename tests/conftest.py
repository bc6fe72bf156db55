"""Test-suite settings: Hypothesis draws from a fixed seed (derandomize), so the suite is
the same on every run and a CI failure reproduces locally; no per-example deadline, since
a 2-core CI machine shares its cores with MuJoCo, Ray and subprocess vehicles."""

from hypothesis import settings

settings.register_profile("repeatable", derandomize=True, deadline=None)
settings.load_profile("repeatable")
