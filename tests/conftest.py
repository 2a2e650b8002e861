"""Shared fixtures: every test gets a seeded generator, never global random state."""

import numpy as np
import pytest


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture
def perceived_min_ranges(monkeypatch: pytest.MonkeyPatch) -> list[float | None]:
    """The `min_range_m` of every frame `Perception.run` is given from here on, in order
    (to check that a camera's minimum range reaches perception)."""
    from perception.pipeline import Perception

    seen: list[float | None] = []
    run = Perception.run

    def spy(self, frame, rng=None):  # type: ignore[no-untyped-def]
        seen.append(frame.min_range_m)
        return run(self, frame, rng)

    monkeypatch.setattr(Perception, "run", spy)
    return seen
