"""Fixtures of the segmentation tests; helpers live in seg_testlib.py."""
import pytest

from seg_testlib import disc_sweep


@pytest.fixture
def tiny_config():
    from dc2core.segmentation import SegConfig

    return SegConfig(size=32, context=1, channels=(4, 8, 16), strides=(2, 2))
