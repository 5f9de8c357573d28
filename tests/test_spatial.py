"""Spatial arms from URDF and MJCF: loading, dynamics against independent implementations,
structural identities, and the closed loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftdo_jax import Gains, SinusoidReference, TwoLinkArm, simulate
from ftdo_jax.arm import bias, coriolis_matrix, gravity_vector, jacobian, mass_matrix
from ftdo_jax.errors import ConfigError

mujoco = pytest.importorskip("mujoco", reason="loading URDF/MJCF needs mujoco (pip install '.[robots]')")

from ftdo_jax.spatial import (  # noqa: E402
    ROBOTS,
    SpatialArm,
    _urdf_for_mujoco,
    link_kinetic_energy,
    load_arm,
    perturb_spatial_arm,
    point_jacobian,
    robot_file,
)

TWO = TwoLinkArm()

#: The paper's arm (Table 1) in a vertical plane: world x–z, gravity −z, both axes
#: along −y so that a positive angle lifts the link (angles from the horizontal, eq. 42).
TWO_LINK_URDF = f"""<?xml version="1.0"?>
<robot name="paper_two_link">
  <link name="base"/>
  <joint name="joint1" type="revolute">
    <parent link="base"/><child link="link1"/>
    <origin xyz="0 0 0"/><axis xyz="0 -1 0"/>
    <limit lower="-10" upper="10" effort="100" velocity="10"/>
  </joint>
  <link name="link1">
    <inertial><origin xyz="{TWO.r1} 0 0"/><mass value="{TWO.m1}"/>
      <inertia ixx="{TWO.I1}" iyy="{TWO.I1}" izz="{TWO.I1}" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <joint name="joint2" type="continuous">
    <parent link="link1"/><child link="link2"/>
    <origin xyz="{TWO.l1} 0 0"/><axis xyz="0 -1 0"/>
  </joint>
  <link name="link2">
    <inertial><origin xyz="{TWO.r2} 0 0"/><mass value="{TWO.m2}"/>
      <inertia ixx="{TWO.I2}" iyy="{TWO.I2}" izz="{TWO.I2}" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><geometry><mesh filename="package://nowhere/link2.stl"/></geometry></visual>
  </link>
  <joint name="tip_joint" type="fixed">
    <parent link="link2"/><child link="tip"/><origin xyz="{TWO.l2} 0 0"/>
  </joint>
  <link name="tip"/>
</robot>
"""

TWO_LINK_MJCF = f"""<mujoco model="paper_two_link">
  <option gravity="0 0 -{TWO.g}"/>
  <worldbody>
    <body name="link1">
      <joint name="joint1" type="hinge" axis="0 -1 0"/>
      <inertial pos="{TWO.r1} 0 0" mass="{TWO.m1}" diaginertia="{TWO.I1} {TWO.I1} {TWO.I1}"/>
      <body name="link2" pos="{TWO.l1} 0 0">
        <joint name="joint2" type="hinge" axis="0 -1 0"/>
        <inertial pos="{TWO.r2} 0 0" mass="{TWO.m2}" diaginertia="{TWO.I2} {TWO.I2} {TWO.I2}"/>
        <body name="tip" pos="{TWO.l2} 0 0"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


@pytest.fixture(scope="module")
def two_link(tmp_path_factory):
    d = tmp_path_factory.mktemp("two_link")
    return {"urdf": load_arm(_write(d, "two.urdf", TWO_LINK_URDF)),
            "mjcf": load_arm(_write(d, "two.xml", TWO_LINK_MJCF))}


def _states(n, count, seed=0):
    rng = np.random.default_rng(seed)
    return [(jnp.asarray(rng.uniform(-np.pi, np.pi, n)), jnp.asarray(rng.uniform(-2, 2, n)))
            for _ in range(count)]


# --------------------------------------------------------------------------- the paper's arm


def test_batched_programs_on_a_spatial_arm_take_the_fast_compile_preset(two_link):
    """``spatial.program_options``: XLA's FAST_COMPILE preset for a SpatialArm (the
    study engine compiles its block program with it), nothing for the closed-form arms."""
    from ftdo_jax import PlanarArm, TwoLinkArm
    from ftdo_jax.runtime import preset_options
    from ftdo_jax.spatial import CPU_PRESET, program_options

    assert CPU_PRESET == "FAST_COMPILE"
    assert program_options(two_link["urdf"]) == preset_options("FAST_COMPILE")
    assert program_options(TwoLinkArm()) == {}
    assert program_options(PlanarArm.from_two_link(TwoLinkArm())) == {}


@pytest.mark.parametrize("kind", ["urdf", "mjcf"])
def test_two_link_file_equals_two_link_arm(two_link, kind):
    """M, C, C q̇ and G of the paper's arm written as a URDF / MJCF equal eqs. (42)–(44),
    and the tip Jacobian's world x and z rows equal eq. (45), to 1e-12."""
    arm = two_link[kind]
    assert isinstance(arm, SpatialArm) and arm.n_joints == 2 and arm.end_effector == "tip"
    for q, dq in _states(2, 6):
        c_two = coriolis_matrix(TWO, q, dq)
        np.testing.assert_allclose(mass_matrix(arm, q), mass_matrix(TWO, q), rtol=0, atol=1e-12)
        np.testing.assert_allclose(coriolis_matrix(arm, q, dq), c_two, rtol=0, atol=1e-12)
        np.testing.assert_allclose(bias(arm, q, dq) - gravity_vector(arm, q), c_two @ dq,
                                   rtol=0, atol=1e-12)
        np.testing.assert_allclose(gravity_vector(arm, q), gravity_vector(TWO, q), rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(point_jacobian(arm, q))[[0, 2]], jacobian(TWO, q), rtol=0,
                                   atol=1e-12)


def test_two_link_closed_loop_equals_two_link_arm(two_link):
    """The closed loop on the file's arm follows the TwoLinkArm run to rounding (0.2 s,
    no force: a spatial arm's force acts in the horizontal plane, the paper's in the
    arm's vertical plane)."""
    from ftdo_jax import NoForce

    ref = SinusoidReference()
    a = simulate(two_link["urdf"], Gains(), (0.2, 0.2), reference=ref, disturbance=NoForce(),
                 t_final=0.2, save_every=20)
    b = simulate(TWO, Gains(), (0.2, 0.2), reference=ref, disturbance=NoForce(), t_final=0.2,
                 save_every=20)
    np.testing.assert_allclose(a.q, b.q, rtol=0, atol=1e-10)
    np.testing.assert_allclose(a.tau, b.tau, rtol=0, atol=1e-8)


# --------------------------------------------------------------------------- independent implementations


def _robot(name):
    try:
        return robot_file(name)
    except ConfigError:
        pytest.skip(f"the {name} model needs example-robot-data (pip install '.[robots]')")


@pytest.fixture(scope="module")
def ur5():
    return load_arm("ur5") if _robot_available("ur5") else None


def _robot_available(name):
    try:
        robot_file(name)
        return True
    except ConfigError:
        return False


def test_ur5_equals_mujoco_c_functions(ur5):
    """M (mj_fullM), the bias (qfrc_bias) and G (qfrc_bias at rest) of MuJoCo's own C
    functions on the same compiled model, at random states, to 1e-10."""
    path = _robot("ur5")
    model = mujoco.MjModel.from_xml_string(_urdf_for_mujoco(open(path).read(), path))
    data = mujoco.MjData(model)
    for q, dq in _states(6, 8, seed=1):
        for v in (dq, jnp.zeros(6)):
            data.qpos[:] = model.qpos0 + np.asarray(q)
            data.qvel[:] = np.asarray(v)
            mujoco.mj_forward(model, data)
            full = np.zeros((6, 6))
            try:
                mujoco.mj_fullM(model, data, full)  # mujoco >= 4
            except TypeError:
                mujoco.mj_fullM(model, full, data.qM)
            np.testing.assert_allclose(mass_matrix(ur5, q), full, rtol=0, atol=1e-10)
            np.testing.assert_allclose(bias(ur5, q, v), data.qfrc_bias, rtol=0, atol=1e-10)
        np.testing.assert_allclose(gravity_vector(ur5, q), data.qfrc_bias, rtol=0, atol=1e-10)


@pytest.mark.parametrize("name", sorted(ROBOTS))
def test_equals_pinocchio(name):
    """M (crba), the bias (rnea at q̈ = 0), G and the end-effector Jacobian of Pinocchio
    on the same URDF, at random states, to 1e-10 (Panda: fingers held at zero)."""
    pin = pytest.importorskip("pinocchio", reason="the agreement test needs pin (pip install '.[robots]')")
    path = _robot(name)
    arm = load_arm(name)
    full = pin.buildModelFromUrdf(path)
    locked = [full.getJointId(j) for j in full.names[1:] if j not in arm.joint_names]
    model = pin.buildReducedModel(full, locked, pin.neutral(full)) if locked else full
    data = model.createData()
    frame = model.getFrameId(arm.end_effector)
    assert tuple(model.names[1:]) == arm.joint_names
    for q, dq in _states(arm.n_joints, 6, seed=2):
        qn, dqn = np.asarray(q), np.asarray(dq)
        m = pin.crba(model, data, qn)
        m = np.triu(m) + np.triu(m, 1).T
        np.testing.assert_allclose(mass_matrix(arm, q), m, rtol=0, atol=1e-10)
        np.testing.assert_allclose(bias(arm, q, dq), pin.rnea(model, data, qn, dqn, 0 * qn),
                                   rtol=0, atol=1e-10)
        np.testing.assert_allclose(gravity_vector(arm, q),
                                   pin.computeGeneralizedGravity(model, data, qn), rtol=0, atol=1e-10)
        pin.framesForwardKinematics(model, data, qn)
        jac = pin.computeFrameJacobian(model, data, qn, frame, pin.LOCAL_WORLD_ALIGNED)
        np.testing.assert_allclose(point_jacobian(arm, q), jac[:3], rtol=0, atol=1e-10)


# --------------------------------------------------------------------------- identities


def _check_skew_and_bias(arm, q, dq):
    _, mdot = jax.jvp(lambda x: mass_matrix(arm, x), (q,), (dq,))
    c = coriolis_matrix(arm, q, dq)
    s = np.asarray(mdot - 2 * c)
    assert np.abs(s + s.T).max() < 1e-10 * max(1.0, np.abs(s).max())
    np.testing.assert_allclose(c @ dq + gravity_vector(arm, q), bias(arm, q, dq), rtol=0, atol=1e-10)
    np.testing.assert_allclose(0.5 * dq @ mass_matrix(arm, q) @ dq, link_kinetic_energy(arm, q, dq),
                               rtol=1e-12)


def test_skew_symmetry_and_bias(ur5):
    """Ṁ − 2C is skew-symmetric (Ṁ by autodiff along q̇), the Christoffel C q̇ + G is the
    Newton–Euler bias, and ½ q̇ᵀ M q̇ is the links' kinetic energy, at random states."""
    if ur5 is None:
        pytest.skip("needs example-robot-data")
    for q, dq in _states(6, 3, seed=3):
        _check_skew_and_bias(ur5, q, dq)


def _release(arm, t_final):
    from ftdo_jax.planar import unforced_energy

    q0 = jnp.linspace(0.3, -0.4, arm.n_joints)
    dq0 = jnp.linspace(-1.0, 1.0, arm.n_joints)
    return unforced_energy(arm, q0, dq0, t_final=t_final, dt=1e-3, save_every=50)


def test_energy_of_the_unforced_two_link_file_arm_is_conserved(two_link):
    """Released with some speed, T + V stays constant to RK4's error (1 s, dt = 1e-3),
    and Ṁ − 2C is skew along the motion."""
    arm = two_link["urdf"]
    _, qs, T, V, div = _release(arm, 1.0)
    e = np.asarray(T + V)
    assert not bool(div) and np.ptp(np.asarray(V)) > 0.1  # it moved
    assert np.abs(e - e[0]).max() < 1e-7 * np.abs(np.asarray(V)).max()
    for q in qs[::5]:
        _check_skew_and_bias(arm, q, jnp.asarray([0.7, -1.3]))


@pytest.mark.slow
def test_energy_of_the_unforced_ur5_is_conserved(ur5):
    """The same on the 6-joint UR5: T + V constant to RK4's error, Ṁ − 2C skew along the motion."""
    if ur5 is None:
        pytest.skip("needs example-robot-data")
    _, qs, T, V, div = _release(ur5, 1.0)
    e = np.asarray(T + V)
    assert not bool(div) and np.ptp(np.asarray(V)) > 1.0
    assert np.abs(e - e[0]).max() < 1e-6 * np.abs(np.asarray(V)).max()
    for q in qs[::5]:
        _check_skew_and_bias(ur5, q, jnp.linspace(-1.0, 1.0, 6))


# --------------------------------------------------------------------------- model error, loading


def test_perturbation_and_payload(two_link):
    """Factors of one leave the arm unchanged; a payload adds its mass, moves the last
    centre of mass towards the tip, and adds m |tip − c|² to the inertia about the joint."""
    arm = two_link["urdf"]
    n = arm.n_joints
    same = perturb_spatial_arm(arm, jnp.ones(3 * n), 0.0)
    for f in ("mass", "com", "inertia"):
        np.testing.assert_allclose(getattr(same, f), getattr(arm, f), rtol=0, atol=1e-15)
    p = 0.5
    heavy = perturb_spatial_arm(arm, jnp.ones(3 * n), p)
    assert float(heavy.mass[-1]) == pytest.approx(TWO.m2 + p)
    q = jnp.asarray([0.3, -0.2])
    two_heavy = TWO.replace(m2=TWO.m2 + p, r2=(TWO.m2 * TWO.r2 + p * TWO.l2) / (TWO.m2 + p),
                            I2=TWO.I2 + TWO.m2 * (TWO.r2 - (TWO.m2 * TWO.r2 + p * TWO.l2) / (TWO.m2 + p)) ** 2
                            + p * (TWO.l2 - (TWO.m2 * TWO.r2 + p * TWO.l2) / (TWO.m2 + p)) ** 2)
    np.testing.assert_allclose(mass_matrix(heavy, q), mass_matrix(two_heavy, q), rtol=0, atol=1e-12)
    np.testing.assert_allclose(gravity_vector(heavy, q), gravity_vector(two_heavy, q), rtol=0, atol=1e-12)


BAD_MJCF = {
    "free": ('<mujoco><worldbody><body name="b"><freejoint/><inertial pos="0 0 0" mass="1" '
             'diaginertia="1 1 1"/></body></worldbody></mujoco>', "free (floating base)"),
    "ball": ('<mujoco><worldbody><body name="b"><joint type="ball"/><inertial pos="0 0 0" mass="1" '
             'diaginertia="1 1 1"/></body></worldbody></mujoco>', "ball"),
    "slide": ('<mujoco><worldbody><body name="b"><joint type="slide" axis="1 0 0"/><inertial pos="0 0 0" '
              'mass="1" diaginertia="1 1 1"/></body></worldbody></mujoco>', "prismatic (slide)"),
    "closed": ('<mujoco><worldbody><body name="a"><joint name="ja" axis="0 1 0"/><inertial pos="1 0 0" '
               'mass="1" diaginertia="1 1 1"/></body><body name="b"><joint name="jb" axis="0 1 0"/>'
               '<inertial pos="1 0 0" mass="1" diaginertia="1 1 1"/></body></worldbody><equality>'
               '<connect body1="a" body2="b" anchor="1 0 0"/></equality></mujoco>', "closed chain"),
    "broken": ("<mujoco><worldbody><body>", "not"),
}


@pytest.mark.parametrize("case", sorted(BAD_MJCF))
def test_unsupported_files_are_refused_in_one_line(tmp_path, case):
    text, words = BAD_MJCF[case]
    with pytest.raises(ConfigError) as exc:
        load_arm(_write(tmp_path, f"{case}.xml", text))
    msg = str(exc.value)
    assert "\n" not in msg and words in msg
    assert "supported: a fixed-base serial chain of revolute" in msg


def test_bad_names_and_paths_are_refused(tmp_path):
    path = _write(tmp_path, "two.urdf", TWO_LINK_URDF)
    with pytest.raises(ConfigError, match="no such link"):
        load_arm(path, end_effector="hand")
    with pytest.raises(ConfigError, match="not a revolute joint on the chain"):
        load_arm(path, joints=["joint3"])
    with pytest.raises(ConfigError, match="file not found"):
        load_arm(str(tmp_path / "missing.urdf"))
    with pytest.raises(ConfigError, match="not valid XML"):
        load_arm(_write(tmp_path, "bad.urdf", "<robot><link"))
    with pytest.raises(ConfigError, match="unknown file type"):
        load_arm(_write(tmp_path, "arm.sdf", "<sdf/>"))
    one = load_arm(path, joints=["joint2"])  # joint 1 held at zero
    assert one.n_joints == 1 and one.joint_names == ("joint2",)


def test_config_and_toml(tmp_path):
    """``--arm FILE.urdf`` and ``[arm] kind = "urdf", file = ...`` build the same arm."""
    from ftdo_jax.config import arm_from_spec

    path = _write(tmp_path, "two.urdf", TWO_LINK_URDF)
    a = arm_from_spec(path)
    b = arm_from_spec("urdf", {"file": path, "end_effector": "tip", "home": [0.1, 0.2]})
    np.testing.assert_allclose(a.inertia, b.inertia)
    assert b.home == (0.1, 0.2)
    with pytest.raises(ConfigError, match="unknown key"):
        arm_from_spec("urdf", {"file": path, "mass": 1})
    with pytest.raises(ConfigError, match="needs arm.file"):
        arm_from_spec("mjcf", {})


# --------------------------------------------------------------------------- closed loop


def test_study_engine_has_no_fallback(two_link, monkeypatch):
    """The study's block program on a spatial arm (model error and payload on) has a
    struct-of-arrays rule for every primitive (traced, not compiled)."""
    from ftdo_jax import soa, study
    from ftdo_jax.scenarios import ScenarioConfig

    def trace_only(block_fn, args, *_, **__):
        jax.make_jaxpr(getattr(block_fn, "__wrapped__", block_fn))(
            jnp.arange(4, dtype=jnp.uint32), *args)

    monkeypatch.setattr(study, "run_chunks", trace_only)
    for families in (("sinusoid", "model_error", "payload", "initial_state"), ("step", "noise")):
        spec = study.StudySpec(loop=study.LoopSpec(t_final=0.003),
                               scenarios=ScenarioConfig(families=families), n=4, block=4,
                               model=two_link["urdf"])
        with soa.count_fallbacks() as c:
            study.run_study(spec)
        assert dict(c) == {}, f"{families}: {dict(c)}"


def test_study_compiles_its_block_program_with_the_spatial_options(two_link, monkeypatch):
    """run_study hands compile_on_devices the model's program_options (stopped there,
    before anything is traced or compiled)."""
    from ftdo_jax import executables, study
    from ftdo_jax.spatial import program_options

    class Stop(Exception):
        pass

    seen = []

    def record(fn, args_by_device, compiler_options=None):
        seen.append(compiler_options)
        raise Stop

    monkeypatch.setattr(executables, "compile_on_devices", record)
    for model in (two_link["urdf"], None):
        spec = study.StudySpec(loop=study.LoopSpec(t_final=0.003), n=4, block=4, model=model)
        with pytest.raises(Stop):
            study.run_study(spec)
    assert seen == [program_options(two_link["urdf"]), {}]


def test_batch_rollout_on_a_spatial_arm_takes_its_program_options(two_link, monkeypatch):
    """batch_rollout compiles its program with the arm's program_options (stopped
    before anything is traced), and with none on the closed-form arms."""
    from ftdo_jax import TwoLinkArm, batch
    from ftdo_jax.spatial import program_options

    class Stop(Exception):
        pass

    seen = []

    def record(*key):
        seen.append(dict(key[-1]))
        raise Stop

    monkeypatch.setattr(batch, "_compiled", record)
    for arm in (two_link["urdf"], TwoLinkArm()):
        with pytest.raises(Stop):
            batch.batch_rollout(arm, q0=jnp.zeros((3, 2)), t_final=0.01)
    assert seen == [program_options(two_link["urdf"]), {}]


def test_tuner_programs_on_a_spatial_arm_take_its_program_options(two_link):
    """The tuner's per-program options (tune.optimise.compiler_options, which
    aot_compile passes to XLA) add the arm's program_options where an argument,
    positional or static, holds a SpatialArm, and are the tuner's alone otherwise."""
    from ftdo_jax.tune.optimise import compiler_options

    from ftdo_jax import TwoLinkArm
    from ftdo_jax.runtime import tuner_compiler_options
    from ftdo_jax.spatial import program_options

    arm = two_link["urdf"]
    both = {**tuner_compiler_options(), **program_options(arm)}
    assert compiler_options(jnp.ones(3), Gains(), arm, None) == both
    assert compiler_options(jnp.ones(3), model=arm) == both
    assert compiler_options(jnp.ones(3), (TwoLinkArm(), {"m": arm})) == both
    assert compiler_options(jnp.ones(3), TwoLinkArm(), None) == tuner_compiler_options()


@pytest.mark.slow  # compiling the gradient of the loop: over a minute on 2 cores
def test_gradient_wrt_gains_matches_finite_differences(two_link):
    """d/d(scale of k1, scale of k0) of ∫|e|² over 0.3 s on the file's arm: jax.grad
    against central differences."""
    arm = two_link["urdf"]

    g0 = Gains()

    def cost(v):
        g = g0.replace(k1=v[0] * jnp.asarray(g0.k1), k0=v[1] * jnp.asarray(g0.k0))
        tr = simulate(arm, g, jnp.asarray([0.2, 0.2]), t_final=0.3, save_every=10)
        return jnp.sum((tr.q - tr.q_ref)[:-1] ** 2) * (tr.t[1] - tr.t[0])

    v0 = jnp.asarray([1.0, 1.0])  # scale factors of k1 and k0
    grad = np.asarray(jax.jit(jax.grad(cost))(v0))
    f = jax.jit(cost)
    h = 1e-5 * np.abs(np.asarray(v0))
    fd = np.array([(f(v0.at[i].add(h[i])) - f(v0.at[i].add(-h[i]))) / (2 * h[i]) for i in range(2)])
    assert np.all(np.isfinite(grad)) and np.abs(fd).min() > 0
    np.testing.assert_allclose(grad, fd, rtol=1e-5)


@pytest.mark.slow
def test_ur5_converges_within_t5(ur5):
    """B-FTTC + FTDO on the 6-joint UR5, from 0.1 rad off its home pose at rest,
    tracking the arm's own reference under the paper's force: every joint's error is
    below 1e-4 rad after T5."""
    if ur5 is None:
        pytest.skip("needs example-robot-data")
    from ftdo_jax import fixed_time_bounds
    from ftdo_jax.reference import default_reference

    gains = Gains().for_joints(6)
    t5 = float(fixed_time_bounds(gains).T5)
    tr = simulate(ur5, gains, jnp.asarray(ur5.home) + 0.1, reference=default_reference(ur5),
                  t_final=2.5, save_every=10)
    after = np.asarray(tr.t) > t5
    assert not bool(tr.diverged)
    assert np.abs(np.asarray(tr.q - tr.q_ref))[after].max() < 1e-4


def test_sweep_grid_spans_two_chosen_joints(two_link):
    """``ftdo sweep --joints I J``: the grid's q(0) on the chosen joints, the base elsewhere."""
    from ftdo_jax.experiments.sweep import grid_scenarios

    ur5 = load_arm("ur5") if _robot_available("ur5") else None
    if ur5 is None:
        pytest.skip("needs example-robot-data")
    base = np.asarray(ur5.home)
    scen = grid_scenarios(np.array([-1.0, 1.0]), np.array([0.0, 0.5, 1.0]), [0.1, 0.2], ur5,
                          jnp.float64, joints=(1, 2), base=base)
    q0 = np.asarray(scen.q0)
    assert q0.shape == (6, 6)
    np.testing.assert_array_equal(q0[:, 1], [-1.0, 1.0] * 3)
    np.testing.assert_array_equal(q0[:, 2], [0.0, 0.0, 0.5, 0.5, 1.0, 1.0])
    np.testing.assert_array_equal(q0[:, [0, 3, 4, 5]], np.tile(base[[0, 3, 4, 5]], (6, 1)))
    np.testing.assert_array_equal(np.asarray(scen.dq0)[0], [0, 0.1, 0.2, 0, 0, 0])
    assert np.asarray(scen.plant.mass).shape == (6, 6)


def test_worst_case_recovers_the_model_error_factors(two_link):
    """The worst-case search reads a drawn plant's factors back (no payload)."""
    from ftdo_jax.tune.worst_case import arm_factors

    arm = two_link["urdf"]
    f = jnp.asarray([[0.9, 1.1, 1.2, 0.8, 1.05, 0.95], [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]])
    plants = jax.vmap(lambda x: perturb_spatial_arm(arm, x, 0.0))(f)
    np.testing.assert_allclose(arm_factors(plants, arm), f, rtol=1e-12)


def test_ur5_tuning_config_is_accepted(ur5):
    """experiments/configs/ur5_tune.toml (docs/spatial.md, "Tuning") passes every
    check of a tuning run, and its starts lie within 0.1 rad of the UR5's home pose."""
    from pathlib import Path

    from ftdo_jax.tune.cli import check_settings, load_config

    if ur5 is None:
        pytest.skip("the UR5 model needs example-robot-data (pip install '.[robots]')")
    path = Path(__file__).resolve().parent.parent / "experiments" / "configs" / "ur5_tune.toml"
    cfg = load_config(str(path))
    check_settings(cfg)
    home = np.asarray(ur5.home)
    s = cfg["scenarios"]
    np.testing.assert_allclose(np.asarray(s["q0_low"]), home - 0.1, atol=1e-12)
    np.testing.assert_allclose(np.asarray(s["q0_high"]), home + 0.1, atol=1e-12)
