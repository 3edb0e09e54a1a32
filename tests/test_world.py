import numpy as np
import pytest

from core.control import SHELL_INERTIA, apply_contact
from core.frames import make_transform
from core.settings import Settings
from core.throws import Throw
from hardware.sim import SimWorld

R = 0.020


def _settings(**sim) -> Settings:
    s = Settings()
    return s.model_copy(update={"sim": s.sim.model_copy(update=sim)})


def _energy(s: np.ndarray) -> float:
    """Kinetic energy per unit mass, translation + rotation of the shell."""
    return 0.5 * float(s[3:6] @ s[3:6]) + 0.5 * SHELL_INERTIA * R**2 * float(s[6:9] @ s[6:9])


def _still_racket(z: float = 0.45, normal=(0.0, 0.0, 1.0)):
    n = np.asarray(normal, dtype=float) / np.linalg.norm(normal)
    x = np.cross([0.0, 1.0, 0.0], n)
    x /= np.linalg.norm(x)
    T = make_transform(np.column_stack([x, np.cross(n, x), n]), np.array([0.5, 0.0, z]))
    return lambda t: T


def test_contact_never_adds_energy_on_a_still_surface():
    rng = np.random.default_rng(0)
    for _ in range(2000):
        s = np.concatenate(
            [rng.normal(size=3), rng.normal(scale=4.0, size=3), rng.normal(scale=200.0, size=3)]
        )
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        out = apply_contact(s, n, np.zeros(3), rng.uniform(0.5, 1.0), rng.uniform(0.0, 1.0), R)
        if out is None:
            assert s[3:6] @ n >= 0.0
            continue
        assert _energy(out) <= _energy(s) + 1e-9
        assert out[3:6] @ n > 0.0  # leaves the surface


def test_normal_restitution_and_rolling_in_the_moving_frame():
    u = np.array([0.0, 0.0, 0.8])
    s = np.array([0, 0, 0, 3.0, 0, -4.0, 0, 0, 0], dtype=float)
    out = apply_contact(s, np.array([0, 0, 1.0]), u, 0.87, 0.25, R)
    assert out[5] - u[2] == pytest.approx(0.87 * (4.0 + 0.8))
    # α = μ(1+e)|v_n|/|v_t| = 0.25·1.87·4.8/3 ≈ 0.75 > 2/5 → rolls: contact point slip is zero
    slip = out[3:6] - u - R * np.cross(out[6:9], [0, 0, 1.0])
    assert np.linalg.norm(slip[:2]) < 1e-12
    assert out[3] == pytest.approx(3.0 * (1 - 2 / 5))
    # a grazing hit slides: friction impulse μ(1+e)|v_n|
    s = np.array([0, 0, 0, 5.0, 0, -0.5, 0, 0, 0], dtype=float)
    out = apply_contact(s, np.array([0, 0, 1.0]), np.zeros(3), 0.87, 0.25, R)
    assert out[3] == pytest.approx(5.0 - 0.25 * 1.87 * 0.5)
    assert out[7] > 0.0  # the friction spins it forward (about +y for motion along +x)


def test_restitution_measured_per_hit_matches_settings():
    world = SimWorld(
        _settings(racket_restitution=0.87, racket_restitution_scatter=0.02),
        np.random.default_rng(1),
    )
    racket = _still_racket()
    ratios = []
    for _ in range(300):
        world.throw(Throw(np.array([0.5, 0.0, 0.9]), np.zeros(3), np.zeros(3)))
        world.advance_to(world.t + 0.5, racket)
        (hit,) = world.take_hits()
        ratios.append(-hit.velocity_out[2] / hit.velocity_in[2])
        world.remove_ball()
    ratios = np.asarray(ratios)
    # drag over the ≤ 2 ms step before the contact shifts the ratio by < 0.5 %
    assert ratios.mean() == pytest.approx(0.87, abs=0.006)
    assert ratios.std() == pytest.approx(0.02, abs=0.005)


def test_ball_passes_the_racket_rim_and_hits_the_floor():
    world = SimWorld(_settings(floor_restitution=0.8), np.random.default_rng(0))
    racket = _still_racket()
    world.throw(Throw(np.array([0.5, 0.3, 1.0]), np.zeros(3), np.zeros(3)))  # 0.3 m off-centre
    world.advance_to(0.6, racket)
    assert world.racket_hits == 0 and world.floor_hits == 1
    assert 0 < world.state[5] < 0.8 * 4.5
    world.advance_to(10.0, racket)
    assert world.state is None  # came to rest: out of play
    assert world.snapshot().state is None


def test_tilted_still_racket_reflects_by_the_mirror_law():
    world = SimWorld(
        _settings(
            racket_restitution=1.0,
            racket_restitution_scatter=0.0,
            racket_friction=0.0,
            coefficient_scatter=0.0,
        ),
        np.random.default_rng(0),
    )
    n = np.array([0.2, -0.1, 1.0])
    n /= np.linalg.norm(n)
    world.state = np.array([0.5, 0.0, 0.8, 0, 0, 0, 0, 0, 0], dtype=float)
    world.model = world.model.ballistic()
    world.advance_to(0.4, _still_racket(normal=n))
    (hit,) = world.take_hits()
    v_in, v_out = hit.velocity_in, hit.velocity_out
    assert np.linalg.norm(v_out) == pytest.approx(np.linalg.norm(v_in), rel=1e-9)
    mirrored = v_in - 2 * (v_in @ n) * n
    assert np.allclose(
        v_out / np.linalg.norm(v_out), mirrored / np.linalg.norm(mirrored), atol=1e-9
    )


def test_the_arms_recorded_path_brackets_any_interval_and_matches_its_poses():
    """The world reads the racket from the simulated controller's motion ring: samples in
    time order covering [t0, t1], on the arm's actual poses, older stretches kept ~4 s."""
    from hardware.sim import SimKukaController

    s = Settings()
    ctrl = SimKukaController(s, np.random.default_rng(4))
    ctrl.restart()
    ctrl._schedule(ctrl._pose + np.array([0.05, -0.03, 0.06, 0.0, 0.1, -0.05]), 0.0)
    poses = {round(t, 3): ctrl.racket_pose_at(t) for t in np.arange(0.0, 0.5, 0.01)}
    track = ctrl.track(0.1234, 0.2345)
    times = track[:, 0]
    assert times[0] <= 0.1234 < times[1] and times[-2] < 0.2345 <= times[-1]
    assert np.all(np.diff(times) > 0.0)
    np.testing.assert_allclose(np.linalg.norm(track[:, 4:7], axis=1), 1.0, atol=1e-12)
    for t, T in poses.items():
        if 0.13 <= t <= 0.23:
            row = np.array([np.interp(t, times, track[:, k]) for k in range(1, 7)])
            np.testing.assert_allclose(row[:3], T[:3, 3], atol=2e-6)  # the path is linear
            np.testing.assert_allclose(row[3:], T[:3, 2], atol=2e-6)  # between 0.5 ms steps
    moving = ctrl.track(0.0, 0.5)
    assert np.ptp(moving[:, 3]) > 0.05  # it did move up
    # asking ahead of the arm's clock moves it on; far older than the ring gives its oldest
    later = ctrl.track(9.0, 9.01)
    assert later[-1, 0] >= 9.01 - 1e-9
    old = ctrl.track(0.0, 0.01)
    assert old[0, 0] > 4.0 and len(old) == 1


def test_a_pose_function_and_the_arms_path_give_the_same_ball():
    """SampledTrack (any pose function) and the controller's own path agree for a still arm."""
    from hardware.sim import SampledTrack, SimKukaController

    s = Settings()
    worlds = []
    for use_track in (True, False):
        ctrl = SimKukaController(s, np.random.default_rng(1))
        world = SimWorld(s, np.random.default_rng(2))
        world.throw(Throw(np.array([0.5, 0.0, 0.9]), np.zeros(3), np.zeros(3)))
        racket = ctrl if use_track else SampledTrack(ctrl.racket_pose_at)
        for t in np.arange(0.0, 0.8, 1 / 60):
            world.advance_to(t, racket)
        worlds.append(world)
    a, b = worlds
    assert a.racket_hits == b.racket_hits >= 1
    np.testing.assert_allclose(a.state, b.state, atol=1e-9)
