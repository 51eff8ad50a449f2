"""Support functions of the catalog's convex sections and the distance built on them."""
import numpy as np
import pytest
from shapely.geometry import Polygon

from catalog.sections import Ellipse, Rect, RoundedRect, SuperEllipse, convex_distance


def _poly(s, n=4000):
    if isinstance(s, Rect):
        return Polygon(s.points())
    return Polygon(s.points(n))


@pytest.mark.parametrize("s1,s2", [
    (SuperEllipse(35, 22.5, 3.0), RoundedRect(35, 22.5, 20.6)),
    (SuperEllipse(35, 22.5, 5.0), Rect(35, 22.5)),
    (Ellipse(40, 15), RoundedRect(40, 15, 14.0)),
    (SuperEllipse(12, 7, 2.5), RoundedRect(12, 7, 3.0)),
    (Rect(60, 30), RoundedRect(60, 30, 10.0)),
])
def test_convex_distance_is_the_hausdorff_distance_of_the_sections(s1, s2):
    want = _poly(s1).hausdorff_distance(_poly(s2))
    # shapely measures between polygon vertices and edges: dense samples put it within 0.01 mm
    assert convex_distance(s1, s2) == pytest.approx(want, abs=0.01)


def test_support_functions_at_the_axes_and_the_diagonal():
    th = np.array([0.0, np.pi / 2, np.pi / 4])
    assert np.allclose(Rect(3, 2).support(th), [3, 2, 5 / np.sqrt(2)])
    assert np.allclose(RoundedRect(3, 2, 1).support(th), [3, 2, 3 / np.sqrt(2) + 1])
    assert np.allclose(Ellipse(3, 2).support(th), [3, 2, np.sqrt(13 / 2)])
    # an exponent-2 superellipse is the ellipse; the distance of a section to itself is 0
    assert np.allclose(SuperEllipse(3, 2, 2.0).support(th), Ellipse(3, 2).support(th))
    assert convex_distance(SuperEllipse(9, 4, 4.0), SuperEllipse(9, 4, 4.0)) == 0.0
    with pytest.raises(ValueError, match="not convex"):
        SuperEllipse(3, 2, 0.8).support(th)
