"""Shared test configuration: strict dtype promotion and the shared data folder."""

from pathlib import Path

import jax
import pytest
from hypothesis import Phase, settings

jax.config.update("jax_numpy_dtype_promotion", "strict")

# Hypothesis' "explain" phase imports libcst, whose DeprecationWarning (an error under
# filterwarnings=error) would hide the falsifying example behind an INTERNALERROR.
settings.register_profile("flash_jax", phases=[p for p in Phase if p is not Phase.explain])
settings.load_profile("flash_jax")

SHARED = Path(__file__).resolve().parents[2] / "shared"
AEDAT_CLIP = SHARED / "data" / "davis346_road.aedat4"


@pytest.fixture
def aedat_clip() -> Path:
    """Path of the real DAVIS346 clip in ../shared, or skip when it is absent."""
    if not AEDAT_CLIP.exists():
        pytest.skip(
            f"shared data not found at {AEDAT_CLIP} (CI places ../shared beside the checkout)"
        )
    return AEDAT_CLIP
