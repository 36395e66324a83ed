"""A PLUS device set's VolumeReconstruction element, and PLUS's clip rectangle and fan as a field."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from dc2core.errors import FileFormatError
from dc2core.io import plus_imaging_field, read_plus_settings
from mhafactory import PLUS_DATA

REAL = PLUS_DATA / "PlusDeviceSet_NwirePhantomFreehand_vtkVolumeReconstructorTest2.xml"


def _xml(tmp_path, attrs: str, name="d.xml") -> Path:
    p = tmp_path / name
    p.write_text(f'<PlusConfiguration version="2.1"><VolumeReconstruction {attrs} /></PlusConfiguration>')
    return p


def test_real_settings():
    st = read_plus_settings(REAL)
    assert st["output_spacing_mm"] == [0.5, 0.5, 0.5] and st["interpolation"] == "linear"
    assert st["compounding"] == "mean" and st["fill_holes"] is False and st["fan_angles_deg"] is None
    assert st["clip_rectangle_origin_px"] == [167, 62] and st["clip_rectangle_size_px"] == [495, 488]
    assert st["plus_attributes"]["Optimization"] == "NONE" and st["source"] == str(REAL)
    field = plus_imaging_field(st, (616, 820))
    rows, cols = np.nonzero(field)
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (62, 550, 167, 662)  # both ends included
    assert field.sum() == 489 * 496


def test_defaults_are_plus_defaults(tmp_path):
    st = read_plus_settings(_xml(tmp_path, 'OutputSpacing="1 1 1"'))
    assert (st["interpolation"], st["compounding"], st["skip_interval"]) == ("nearest", "mean", 1)
    assert st["clip_rectangle_size_px"] == [0, 0] and st["fan_radius_stop_px"] == 500.0
    assert st["fan_origin_px"] == [0.0, 0.0] and st["pixel_rejection_threshold"] is None
    assert plus_imaging_field(st, (5, 7)).all()  # no clip rectangle, no fan: the whole frame


def test_fan_is_plus_fan(tmp_path):
    st = read_plus_settings(_xml(tmp_path, 'OutputSpacing="0.5 0.5 0.5" FanAnglesDeg="30 -30" FanOriginPixel="75 10" '
                                           'FanRadiusStartPixel="20" FanRadiusStopPixel="80" '
                                           'ClipRectangleOrigin="0 0" ClipRectangleSize="150 100"'))
    assert st["fan_angles_deg"] == [30.0, -30.0]
    f = plus_imaging_field(st, (100, 150))
    row = lambda depth: 10 + depth  # noqa: E731
    assert f[row(50), 75] and f[row(20), 75] and f[row(80), 75]  # on the axis, both radii included
    assert not f[row(19), 75] and not f[row(81), 75]
    inside = 75 + int(math.floor(50 * math.tan(math.radians(29))))
    outside = 75 + int(math.ceil(50 * math.tan(math.radians(31))))
    assert f[row(50), inside] and f[row(50), 150 - inside] and not f[row(50), outside]
    assert not f[5, 75]  # above the fan origin (y < 0)
    assert not f[row(0), 75]  # the origin itself is nearer than r_start = 20
    st0 = {**st, "fan_radius_start_px": 0.0}
    assert plus_imaging_field(st0, (100, 150))[10, 75]  # PLUS keeps the 0 / 0 pixel
    swapped = {**st, "fan_angles_deg": [-30.0, 30.0]}
    assert np.array_equal(plus_imaging_field(swapped, (100, 150)), f)  # PLUS sorts the two edges


def test_deprecated_spellings_and_precedence(tmp_path):
    old = read_plus_settings(_xml(tmp_path, 'OutputSpacing="1 1 1" FanAngles="-20 20" FanOrigin="3 4" FanDepth="99" '
                                            'Calculation="MAXIMUM"'))
    assert old["fan_angles_deg"] == [-20.0, 20.0] and old["fan_origin_px"] == [3.0, 4.0]
    assert old["fan_radius_stop_px"] == 99.0 and old["compounding"] == "max"
    both = read_plus_settings(_xml(tmp_path, 'OutputSpacing="1 1 1" FanAngles="-20 20" FanAnglesDeg="-10 10" '
                                             'FanDepth="99" FanRadiusStopPixel="50" Compounding="OFF"', "b.xml"))
    assert both["fan_angles_deg"] == [-10.0, 10.0] and both["fan_radius_stop_px"] == 50.0  # the newer names win
    assert both["compounding"] == "latest"
    none = read_plus_settings(_xml(tmp_path, 'OutputSpacing="1 1 1" FanAnglesDeg="0 0"', "c.xml"))
    assert none["fan_angles_deg"] is None  # PLUS: both 0 = no fan clipping


@pytest.mark.parametrize("attrs, words", [
    ('Interpolation="CUBIC"', "Interpolation='CUBIC'; PLUS accepts NEAREST_NEIGHBOR, LINEAR"),
    ('OutputSpacing="0.5 0.5"', "OutputSpacing='0.5 0.5' has 2 values, expected 3"),
    ('ClipRectangleOrigin="a b"', "is not 2 numbers"),
    ('FillHoles="MAYBE"', "FillHoles='MAYBE'"),
])
def test_bad_values_name_the_file(tmp_path, attrs, words):
    p = _xml(tmp_path, attrs)
    with pytest.raises(FileFormatError, match=words) as info:
        read_plus_settings(p)
    assert "d.xml" in str(info.value)


def test_missing_or_repeated_element(tmp_path):
    p = tmp_path / "none.xml"
    p.write_text("<PlusConfiguration><CoordinateDefinitions/></PlusConfiguration>")
    with pytest.raises(FileFormatError, match="no <VolumeReconstruction> element"):
        read_plus_settings(p)
    q = tmp_path / "two.xml"
    q.write_text("<PlusConfiguration><DataCollection><Device><VolumeReconstruction/></Device>"
                 "<Device><VolumeReconstruction/></Device></DataCollection></PlusConfiguration>")
    with pytest.raises(FileFormatError, match="2 <VolumeReconstruction> elements"):
        read_plus_settings(q)
    r = tmp_path / "server.xml"  # PlusServer: the element sits inside its VirtualVolumeReconstructor device
    r.write_text('<PlusConfiguration><DataCollection><Device Type="VirtualVolumeReconstructor">'
                 '<VolumeReconstruction OutputSpacing="0.15 0.15 0.15" ImageCoordinateFrame="Image" '
                 'ReferenceCoordinateFrame="Reference"/></Device></DataCollection></PlusConfiguration>')
    st = read_plus_settings(r)
    assert st["output_spacing_mm"] == [0.15, 0.15, 0.15] and st["reference_frame"] == "Reference"
