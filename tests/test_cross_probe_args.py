"""benchmarks/cross_probe.py: which calibration counts the speckle-net is calibrated on."""
import argparse

from benchmarks.cross_probe import speckle_counts


def test_speckle_counts_keep_one_and_the_calibration_set_and_drop_impossible_ones():
    assert speckle_counts(argparse.Namespace(calibration=10, counts=[4, 0, 12, 4])) == [1, 4, 10]
    assert speckle_counts(argparse.Namespace(calibration=4, counts=[])) == [1, 4]
    assert speckle_counts(argparse.Namespace(calibration=1, counts=[4])) == [1]
