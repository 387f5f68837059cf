import numpy as np
import pytest

from cspr_hil.errors import ConfigError, TrajectoryError
from cspr_hil.control.references import (CirclePath, CircleReference, CsvReference, FunctionReference, PolylinePath, SegmentPath, build_reference, quintic)


def test_quintic_is_rest_to_rest():
    s, ds, dds = quintic(np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(s, [0, 0.5, 1])
    np.testing.assert_allclose(ds[[0, 2]], 0)
    np.testing.assert_allclose(dds[[0, 2]], 0, atol=1e-12)


def test_scenarios_match_facts(cfg):
    home = np.array(cfg.rig.geometry.home_m)
    line = build_reference(cfg.scenario("line"), home)
    assert line.duration_s == 5.0
    p, v, a = line.sample(np.array([0.0, 1.0, 4.0, 5.0]))
    np.testing.assert_allclose(p[0], home); np.testing.assert_allclose(p[1], home)
    np.testing.assert_allclose(p[2], home + [0.3, 0.2, -0.2]); np.testing.assert_allclose(v[[0, 3]], 0)
    circ = build_reference(cfg.scenario("circle"), home)
    p, v, a = circ.sample(np.array([0.0, 2.5, 5.0]))
    np.testing.assert_allclose(p[0], home + [0.4, 0, 0], atol=1e-12)
    np.testing.assert_allclose(p[1], home - [0.4, 0, 0], atol=1e-12)
    np.testing.assert_allclose(p[2], p[0], atol=1e-12)
    step = build_reference(cfg.scenario("step"), home)
    p, v, a = step.sample(np.array([0.49, 0.5]))
    np.testing.assert_allclose(p[1] - p[0], [0, 0, -0.1]); assert not v.any() and not a.any()


def test_circle_derivatives_consistent():
    c = CircleReference([0, 0.3, -1], 0.4, 5.0)
    t = np.linspace(0, 5, 50001)
    p, v, a = c.sample(t)
    h = t[1] - t[0]
    np.testing.assert_allclose(np.gradient(p, h, axis=0)[2:-2], v[2:-2], atol=1e-6)
    np.testing.assert_allclose(np.gradient(v, h, axis=0)[2:-2], a[2:-2], atol=1e-5)


def test_contour_distance_is_to_the_path_not_the_vertices():
    circle = CirclePath([0, 0, 0], 0.4)
    rng = np.random.default_rng(0)
    q = rng.normal(size=(200, 3)) * 0.05 + circle.polyline(200)
    exact = circle.distance(q)
    poly = PolylinePath(circle.polyline(20001))
    np.testing.assert_allclose(poly.distance(q), exact, atol=2e-8)  # chord error R (dphi)^2/8 ~ 5e-9
    # nearest-vertex distance of a coarse sampling overstates the error
    coarse = circle.polyline(400)
    nearest_vertex = np.min(np.linalg.norm(q[:, None] - coarse[None], axis=2), axis=1)
    assert nearest_vertex.max() > exact.max() or np.max(nearest_vertex - exact) > 1e-4
    seg = SegmentPath([0, 0, 0], [1, 0, 0])
    np.testing.assert_allclose(seg.distance(np.array([[0.5, 0.1, 0], [-1, 0, 0], [2, 0, 1]])), [0.1, 1, np.sqrt(2)])


def test_function_and_csv_references(tmp_path):
    fn = FunctionReference(lambda t: np.stack([0.1 * t, 0.3 + 0 * t, -1 - 0.05 * t ** 2], axis=1), 2.0)
    p, v, a = fn.sample(np.array([1.0]))
    np.testing.assert_allclose(v[0], [0.1, 0, -0.1], atol=1e-6)
    np.testing.assert_allclose(a[0], [0, 0, -0.1], atol=1e-4)
    t = np.linspace(0, 2, 41)
    rows = np.column_stack([t, 0.1 * np.sin(t), 0.3 + 0 * t, -1 + 0.05 * t])
    f = tmp_path / "path.csv"
    np.savetxt(f, rows, delimiter=",", header="t,x,y,z", comments="")
    ref = CsvReference(f)
    assert ref.duration_s == pytest.approx(2.0)
    p, v, _ = ref.sample(np.array([1.0]))
    np.testing.assert_allclose(p[0], [0.1 * np.sin(1), 0.3, -0.95], atol=1e-6)
    np.testing.assert_allclose(v[0], [0.1 * np.cos(1), 0, 0.05], atol=1e-4)
    bad = tmp_path / "bad.csv"
    bad.write_text("t,x,y,z\n0,0,0,0\n1,0,0,x\n")
    with pytest.raises(ConfigError, match="bad.csv: line 3, column 4: 'x' is not a number"):
        CsvReference(bad)


# ----- degenerate segments: dwells, repeated points ------------------------------------------
def _exact_distance_to_segments(q, vertices):
    """Brute force over the proper segments (length > 0) and the vertices, in plain float
    arithmetic per segment: the reference the polyline's pruned projection must match."""
    v = np.asarray(vertices, float)
    best = np.full(len(q), np.inf)
    for a, b in zip(v[:-1], v[1:]):
        d = b - a
        L2 = float(d @ d)
        if L2 < 1e-24:
            dist = np.linalg.norm(q - a, axis=1)
        else:
            t = np.clip((q - a) @ d / L2, 0.0, 1.0)
            dist = np.linalg.norm(q - (a + t[:, None] * d), axis=1)
        best = np.minimum(best, dist)
    return best


def test_polyline_with_dwells_and_repeated_points_is_finite_and_exact():
    """A path along x through the origin (coordinates near 0 make tiny steps representable)
    with a dwell made of steps of 3e-160 m (squared: a subnormal, whose reciprocal overflows;
    a point exactly on such a vertex gave 0 x inf = NaN: the NaN of issue 13), 1e-175 m
    (squared: underflows to 0), exact repeats, and a corner."""
    x = np.concatenate([np.linspace(-0.2, 0.0, 50), 3e-160 * np.arange(1, 40), np.zeros(5),
                        1e-175 * np.arange(1, 5), np.linspace(1e-3, 0.2, 50)])
    v = np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)
    v = np.vstack([v, [[0.2, 0.1, 0.0], [0.2, 0.1, 0.0], [0.2, 0.2, 0.05]]])
    poly = PolylinePath(v)
    rng = np.random.default_rng(3)
    q = np.vstack([rng.normal(scale=0.05, size=(300, 3)), v[52:58],          # points on the dwell's vertices
                   [[0.0, 0.0, 0.0], [1e-170, 0.0, 0.0], [0.0, 1e-9, 0.0], [0.0, 0.0, 3e-5], [0.2, 0.1, 0.0]]])
    d = poly.distance(q)
    assert np.all(np.isfinite(d))
    np.testing.assert_allclose(d, _exact_distance_to_segments(q, v), rtol=0, atol=1e-12)
    # on the x axis between -0.2 and 0.2 the exact distance is the distance to that axis
    on = (np.abs(q[:, 0]) <= 0.2) & (q[:, 2] <= 0.0)
    np.testing.assert_allclose(d[on][:5], np.minimum(np.hypot(q[on, 1], q[on, 2]), d[on])[:5], atol=1e-12)
    assert d[-5] == 0.0 and d[-4] == pytest.approx(1e-170, abs=1e-12) and d[-3] == pytest.approx(1e-9, rel=1e-6)
    np.testing.assert_array_equal(d[300:306], 0.0)
    assert poly.v.shape[0] < v.shape[0]                    # the dwell merged into one vertex


def test_csv_path_with_a_dwell_has_a_finite_contour_error_equal_to_the_line(tmp_path):
    """A lab's CSV: 3 s at rest at a point with x = 0, a 5th-degree move along a line, 2 s at
    rest (t every 10 ms). The spline through the dwell steps by ~1e-162 m; the contour error
    was NaN. Every vertex lies on the line, so the distance must be the segment distance."""
    t = np.arange(0, 8.001, 0.01)
    s = np.clip((t - 3) / 3, 0, 1)
    s = s ** 3 * (10 - 15 * s + 6 * s * s)
    a, off = np.array([0.0, 0.311, -1.0]), np.array([0.3, 0.2, -0.2])
    f = tmp_path / "dwell.csv"
    np.savetxt(f, np.column_stack([t, a + s[:, None] * off]), delimiter=",", header="t,x,y,z", comments="")
    ref = CsvReference(f)
    raw = ref._sp(np.linspace(0, ref.duration_s, 20001))
    steps = np.linalg.norm(np.diff(raw, axis=0), axis=1)
    assert steps[steps > 0].min() < 1e-150                 # the degenerate segments are really there
    rng = np.random.default_rng(5)
    q = a + rng.uniform(0, 1, size=(400, 1)) * off + rng.normal(scale=2e-4, size=(400, 3))
    d = ref.path.distance(q)
    assert np.all(np.isfinite(d))
    np.testing.assert_allclose(d, SegmentPath(a, a + off).distance(q), rtol=0, atol=1e-9)


def test_polyline_pruning_matches_brute_force_on_a_dense_self_crossing_curve(cfg):
    ref = build_reference(cfg.scenario("lemniscate"), cfg.rig.geometry.home_m)
    rng = np.random.default_rng(7)
    q = ref.sample(rng.uniform(0, ref.duration_s, 200))[0] + rng.normal(scale=2e-3, size=(200, 3))
    np.testing.assert_allclose(ref.path.distance(q), _exact_distance_to_segments(q, ref.path.v), rtol=0, atol=1e-15)


def test_lemniscate_is_geronos_figure_eight(cfg):
    """x = a sin(phi), y = (a/2) sin(2 phi) about home, phi by the quintic over move_s;
    derivatives consistent with the positions, rest at both ends."""
    home = np.array(cfg.rig.geometry.home_m)
    ref = build_reference(cfg.scenario("lemniscate"), home)
    assert ref.duration_s == 6.0 and ref.a == 0.3
    t = np.linspace(0, 6, 60001)
    p, v, a = ref.sample(t)
    d = p - home
    np.testing.assert_allclose(d[:, 0] ** 4, 0.3 ** 2 * (d[:, 0] ** 2 - d[:, 1] ** 2), atol=1e-15)   # Gerono: x^4 = a^2 (x^2 - y^2)
    np.testing.assert_allclose(d[:, 2], 0.0)
    np.testing.assert_allclose(p[[0, -1]], [home, home], atol=1e-12)
    np.testing.assert_allclose(v[[0, -1]], 0.0, atol=1e-12)
    h = t[1] - t[0]
    np.testing.assert_allclose(np.gradient(p, h, axis=0)[2:-2], v[2:-2], atol=1e-6)
    np.testing.assert_allclose(np.gradient(v, h, axis=0)[2:-2], a[2:-2], atol=1e-5)
    assert np.abs(d[:, 0]).max() == pytest.approx(0.3, rel=1e-6) and np.abs(d[:, 1]).max() == pytest.approx(0.15, rel=1e-6)


def test_lissajous_excitation_starts_and_ends_at_rest(cfg):
    home = np.array(cfg.rig.geometry.home_m)
    ref = build_reference(cfg.scenario("identify"), home)
    t = np.linspace(0, ref.duration_s, 120001)
    p, v, a = ref.sample(t)
    np.testing.assert_allclose(p[[0, -1]], [home, home], atol=1e-12)
    np.testing.assert_allclose(v[[0, -1]], 0.0, atol=1e-12)
    np.testing.assert_allclose(a[[0, -1]], 0.0, atol=1e-9)
    h = t[1] - t[0]
    np.testing.assert_allclose(np.gradient(p, h, axis=0)[2:-2], v[2:-2], atol=1e-6)
    np.testing.assert_allclose(np.gradient(v, h, axis=0)[2:-2], a[2:-2], atol=5e-4)  # the jerk jumps where the ramps start
    mid = (t > 1.0) & (t < ref.duration_s - 1.0)
    np.testing.assert_allclose(p[mid] - home, ref.A * np.sin(t[mid, None] * ref.w + ref.ph), atol=1e-12)
