"""Hostile input, table-driven: every case is refused with exit status 2 and one line.

Each command-line case runs ``ftdo_jax.cli.main`` in-process and checks: exit
status 2; exactly one line on stderr, ``ftdo: error: ...``, naming the field
and the value (and, for a ConfigError, what is allowed after the colon); no
traceback; no file changed in an existing output directory; and no program
of the package compiled (every case is refused before JAX compiles a rollout,
a draw or an objective). Library cases check that the entry points raise
ConfigError with a one-line message.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import warnings

import numpy as np
import pytest

from ftdo_jax.cli import main
from ftdo_jax.errors import ConfigError

# --------------------------------------------------------------------------- files

CONFIGS = {
    "sim_t_string": '[simulation]\nt_final = "5"\n',
    "sim_dt_bool": "[simulation]\ndt = true\n",
    "sim_q0_strings": '[simulation]\nq0 = ["a", "b"]\n',
    "sim_q0_nested": "[simulation]\nq0 = [[0.1], [0.2]]\n",
    "sim_q0_empty": "[simulation]\nq0 = []\n",
    "sim_q0_nan": "[simulation]\nq0 = [nan, 0.1]\n",
    "sim_dtype": '[simulation]\ndtype = "float16"\n',
    "sim_save_every": "[simulation]\nsave_every = 2.5\n",
    "sim_controller_int": "[simulation]\ncontroller = 3\n",
    "sim_eps_inf": "[simulation]\neps = inf\n",
    "ref_nan": "[reference]\namplitude = [nan, 1.0]\n",
    "ref_len": "[reference]\namplitude = [1.0, 1.0, 1.0]\n",
    "ref_string": '[reference]\namplitude = "big"\n',
    "ref_empty": "[reference]\nphase = []\n",
    "dist_nan": "[disturbance]\namplitude = [nan, 0.2]\n",
    "dist_inf": "[disturbance]\nkind = 'constant'\nvalue = [inf, 0.0]\n",
    "dist_axes": "[disturbance]\namplitude = [0.1, 0.2, 0.3]\n",
    "dist_kind_int": "[disturbance]\nkind = 3\n",
    "dist_nested_bad": "[disturbance]\nkind = 'multisine'\namplitude = [[0.1], [0.1, 0.2]]\n",
    "arm_nan": "[arm]\nm1 = nan\n",
    "arm_list": "[arm]\nm1 = [1.0, 2.0]\n",
    "arm_string": '[arm]\nm1 = "heavy"\n',
    "arm_bool": "[arm]\ng = true\n",
    "planar_mismatch": "[arm]\nkind = 'planar'\nmass = [1.0, 1.0]\nlength = [1.0]\n",
    "gains_alpha_list": "[gains]\nalpha = [20.0, 20.0]\n",
    "gains_m_string": '[gains]\nm = "9"\n',
    "gains_nested": "[gains]\nkappa1 = [[35.0, 35.0]]\n",
    "gains_empty_list": "[gains]\nkappa2 = []\n",
    "gains_bool": "[gains]\nk1 = true\n",
    "gains_beta1_inf": "[gains]\nbeta1 = inf\n",
    "gains_len3": "[gains]\nkappa4 = [100.0, 1000.0, 1000.0]\n",
    "mc_n_string": '[montecarlo]\nn = "10"\n',
    "mc_tol_bool": "[montecarlo]\ntol = true\n",
    "mc_controllers_int": "[montecarlo]\ncontrollers = 5\n",
    "scen_q0_len": "[scenarios]\nq0 = [0.1, 0.2, 0.3]\n",
    "scen_noise_nan": "[scenarios]\nnoise_q = nan\n",
    "scen_box_string": '[scenarios]\nq0_low = "a"\n',
    "scen_families_int": "[scenarios]\nfamilies = 3\n",
    "tune_bool_string": '[tune]\ntune_exponents = "yes"\n',
    "tune_fresh_int": "[tune]\nfresh_batches = 1\n",
    "tune_dt": "[objective]\ndt = 0.01\n",
    "tune_t_nan": "[objective]\nt_final = nan\n",
    "tune_t_multiple": "[objective]\nt_final = 0.0015\n",
    "tune_range_string": '[tune]\nalpha1_range = ["a", 0.9]\n',
    "tune_train_float": "[tune]\ntrain_size = 2.5\n",
    "tune_unknown": "[tune]\nfoo = 1\n",
    "tune_gains_nan": "[gains]\nk1 = nan\n",
    "tune_eps0": "[objective]\neps = 0.0\n",
    "tune_schedule": '[tune]\nschedule = "sawtooth"\n',
    "tune_gradient_mode": '[tune]\ngradient_mode = "sideways"\n',
    "tune_seed_neg": "[tune]\nseed = -4\n",
    "ctpd_nan": "[simulation]\ncontroller = 'ctpd'\n[gains]\nkp = nan\n",
    "ctpd_joints": "[simulation]\ncontroller = 'ctpd'\n[gains]\nkp = [1.0, 2.0, 3.0]\n",
    "tune_mn": "[tune]\nmn_pairs = [[8, 13]]\n",
    "tune_baselines_int": "[tune]\nbaselines = 5\n",
    "multisine_huge": "[scenarios]\nfamilies = ['multisine']\nmultisine_components = 100000\n",
    "mc_out_int": "[montecarlo]\nout = 5\n",
    "scen_big_box": "[scenarios]\nq0_low = 200\nq0_high = 500\n",
    "scen_noise_inf": "[scenarios]\nnoise_dq = inf\n",
    "unknown_table": "[plant]\nm1 = 3\n",
    "top_level_value": "speed = 3\n",
    "bad_toml": "[simulation\nt_final = 1\n",
}

GAINS = {
    "list.json": "[1, 2, 3]",
    "string.json": '"k1 = 15"',
    "number.json": "15",
    "empty.json": '{"gains": {}}',
    "empty_top.json": "{}",
    "gains_list.json": '{"gains": [15.0]}',
    "alpha_joint.json": '{"gains": {"alpha": [20.0, 10.0]}}',
    "beta_joint.json": '{"gains": {"beta": [5.0, 5.0]}}',
    "nan.json": '{"gains": {"k1": NaN}}',
    "inf.json": '{"gains": {"beta1": 1e999}}',
    "nested.json": '{"gains": {"kappa1": [[1.0, 2.0], [3.0, 4.0]]}}',
    "emptylist.json": '{"gains": {"kappa1": []}}',
    "strings.json": '{"gains": {"k1": "15"}}',
    "bool.json": '{"gains": {"k1": true}}',
    "null.json": '{"gains": {"k1": null}}',
    "badjson.json": '{"gains": {"k1": 1.0,',
    "joints3.json": '{"gains": {"kappa1": [35.0, 35.0, 35.0]}}',
    "joints2.json": '{"gains": {"kappa1": [35.0, 35.0]}}',
    "unknown.json": '{"gains": {"zeta": 1.0}}',
    "m_even.json": '{"gains": {"m": 8}}',
    "m_float.json": '{"gains": {"m": 9.5}}',
    "alpha1_one.json": '{"gains": {"alpha1": 1.0}}',
    "negative.json": '{"gains": {"k0": -0.5}}',
    "bad.toml": "[gains\nk1 = 1\n",
}


def _write_study(path, *, run_json=None, manifest=None, chunk=None, chunk_dir=False):
    path.mkdir(parents=True)
    if run_json is not None:
        (path / "run.json").write_text(run_json)
    chunks = path / "chunks" / "bfttc_ftdo"
    chunks.mkdir(parents=True)
    if manifest is not None:
        (chunks / "study.json").write_text(manifest)
    if chunk is not None:
        (chunks / "chunk_00000.npz").write_bytes(chunk)
    if chunk_dir:
        (chunks / "chunk_00000.npz").mkdir()


RUN_JSON = {"controller": ["bfttc_ftdo"], "n": 8, "seed": 1, "t_final": 0.1, "family": None,
            "model_error": None, "chunk": 4, "block": 2, "gains": None, "config": None,
            "arm": None, "dt": None, "eps": None, "tol": None, "dtype": "float64",
            "plots": False}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("hostile")
    for name, text in CONFIGS.items():
        (root / f"{name}.toml").write_text(text)
    (root / "binary.toml").write_bytes(b"\x00\x01\x02\xff" * 64)
    g = root / "gains"
    g.mkdir()
    for name, text in GAINS.items():
        (g / name).write_text(text)
    (g / "binary.json").write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00" * 20)
    (g / "latin1.json").write_bytes('{"gains": {"k1": "\xe9"}}'.encode("latin-1"))
    existing = root / "existing"
    existing.mkdir()
    (existing / "keep.txt").write_text("results of an earlier run\n")
    (existing / "summary.json").write_text('{"n": 3}\n')
    (root / "afile.txt").write_text("not a directory\n")
    _write_study(root / "study", run_json=json.dumps(RUN_JSON))
    _write_study(root / "runjson_corrupt", run_json='{"n": 8, "seed"')
    _write_study(root / "runjson_list", run_json="[1, 2, 3]")
    _write_study(root / "runjson_keys", run_json='{"samples": 3}')
    _write_study(root / "runjson_binary", run_json="\x00\x01")
    foreign = {"sha256": "0" * 64, "study": {"n": 99, "seed": 42}}
    _write_study(root / "foreign", run_json=json.dumps(RUN_JSON), manifest=json.dumps(foreign),
                 chunk=b"PK\x03\x04 not really a chunk")
    _write_study(root / "manifest_corrupt", manifest='{"sha256": "ab', chunk=b"x")
    _write_study(root / "manifest_list", manifest="[1]", chunk=b"x")
    _write_study(root / "chunk_is_dir", chunk_dir=True)
    _write_study(root / "finished", run_json=json.dumps(RUN_JSON))
    (root / "finished" / "summary.json").write_text('{"n": 8}\n')
    _write_study(root / "restored_bad_n", run_json='{"n": "abc"}')
    _write_study(root / "restored_bad_plots", run_json='{"n": 4, "plots": "yes"}')
    _write_study(root / "restored_bad_config", run_json='{"n": 4, "config": "/nonexistent.toml"}')
    (g / "deep.json").write_text("[" * 100000 + "]" * 100000)
    return root


def _fill(arg: str, w) -> str:
    return (arg.replace("{root}", str(w)).replace("{existing}", str(w / "existing"))
            .replace("{file}", str(w / "afile.txt")).replace("{g}", str(w / "gains")))


def _snapshot(w) -> dict:
    """Every file under the fixture folder: (size, mtime, sha256)."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(w):
        for d in dirnames:
            out[os.path.join(dirpath, d)] = "dir"
        for f in filenames:
            p = os.path.join(dirpath, f)
            st = os.stat(p)
            with open(p, "rb") as fh:
                out[p] = (st.st_size, st.st_mtime_ns, hashlib.sha256(fh.read()).hexdigest())
    return out


# --------------------------------------------------------------------------- the table

E = "{existing}"
CASES = [
    # ---- simulate: numbers
    ("sim-tfinal-nan", ["simulate", "--t-final", "nan"], ["t_final", "nan"]),
    ("sim-tfinal-inf", ["simulate", "--t-final", "inf"], ["t_final", "inf"]),
    ("sim-tfinal-neg", ["simulate", "--t-final", "-1"], ["t_final", "-1.0"]),
    ("sim-tfinal-huge", ["simulate", "--t-final", "1e7"], ["t_final", "1e+08 steps"]),
    ("sim-tfinal-nonmultiple", ["simulate", "--t-final", "0.0015"], ["t_final", "0.0015", "whole number"]),
    ("sim-tfinal-memory", ["simulate", "--t-final", "50000", "--dt", "0.001"], ["t_final", "GiB"]),
    ("sim-dt-nan", ["simulate", "--dt", "nan"], ["dt", "nan"]),
    ("sim-dt-inf", ["simulate", "--dt", "inf"], ["dt", "inf"]),
    ("sim-dt-unstable", ["simulate", "--t-final", "0.5", "--dt", "0.01"], ["dt", "0.01", "dt <="]),
    ("sim-eps-nan", ["simulate", "--eps", "nan"], ["eps", "nan"]),
    ("sim-eps-neg", ["simulate", "--eps=-1"], ["eps", "-1.0", ">= 0"]),
    ("sim-tol-nan", ["simulate", "--tol", "nan"], ["tol", "nan"]),
    ("sim-tol-neg", ["simulate", "--tol=-0.1"], ["tol", "-0.1"]),
    ("sim-tol-inf", ["simulate", "--tol", "inf"], ["tol", "inf"]),
    ("sim-q0-nan", ["simulate", "--q0", "nan", "0.1"], ["q0", "nan"]),
    ("sim-q0-inf", ["simulate", "--q0", "inf", "0.1"], ["q0", "inf"]),
    ("sim-dq0-nan", ["simulate", "--dq0", "0.0", "nan"], ["dq0", "nan"]),
    ("sim-q0-count", ["simulate", "--q0", "0.1"], ["q0", "[0.1]", "per joint (2)"]),
    ("sim-q0-count3", ["simulate", "--q0", "0.1", "0.2", "0.3"], ["q0", "per joint (2)"]),
    ("sim-save-every-0", ["simulate", "--save-every", "0"], ["save_every", "0"]),
    ("sim-save-every-divide", ["simulate", "--t-final", "0.5", "--save-every", "7"], ["save_every", "7", "500 steps"]),
    ("sim-int-abc", ["simulate", "--save-every", "abc"], ["--save-every", "abc"]),
    ("sim-float-abc", ["simulate", "--t-final", "abc"], ["--t-final", "abc"]),
    ("sim-dtype", ["simulate", "--dtype", "float16"], ["--dtype", "float16"]),
    ("sim-unknown-flag", ["simulate", "--speed", "3"], ["--speed"]),
    # ---- simulate: paths
    ("sim-out-dir", ["simulate", "--out", E], ["out", "existing", "directory"]),
    ("sim-out-missing-parent", ["simulate", "--out", "{root}/missing/x.npz"], ["out", "missing", "does not exist"]),
    ("sim-out-under-file", ["simulate", "--out", "{file}/x.npz"], ["out", "afile.txt", "not a directory"]),
    ("sim-out-suffix", ["simulate", "--out", E + "/x.txt"], ["out", "x.txt", ".npz"]),
    ("sim-out-empty", ["simulate", "--out", ""], ["out", "''"]),
    ("sim-plot-suffix", ["simulate", "--plot", E + "/x.gif"], ["plot", "x.gif", ".png"]),
    ("sim-plot-dir", ["simulate", "--plot", E], ["plot", "existing", "directory"]),
    ("sim-plot-beside-out", ["simulate", "--out", "{root}/missing/t.npz", "--plot"], ["out", "missing"]),
    # ---- simulate: arm and controller
    ("sim-arm-planar1000", ["simulate", "--arm", "planar:1000"], ["arm", "planar:1000", "at most 64"]),
    ("sim-arm-planar0", ["simulate", "--arm", "planar:0"], ["arm", "planar:0"]),
    ("sim-arm-planar-abc", ["simulate", "--arm", "planar:abc"], ["arm", "planar:abc"]),
    ("sim-arm-empty", ["simulate", "--arm", ""], ["arm", "''"]),
    ("sim-arm-unknown", ["simulate", "--arm", "scara"], ["arm", "scara", "allowed"]),
    ("sim-arm-missing-file", ["simulate", "--arm", "{root}/none.toml"], ["arm", "none.toml", "not found"]),
    ("sim-arm-binary-file", ["simulate", "--arm", "{root}/binary.toml"], ["binary.toml", "binary"]),
    ("sim-controller", ["simulate", "--controller", "pid"], ["controller", "pid", "allowed"]),
    ("sim-controller-empty", ["simulate", "--controller", ""], ["controller", "''"]),
    # ---- simulate: gains files
    ("sim-gains-list", ["simulate", "--gains", "{g}/list.json"], ["gains", "list.json", "list"]),
    ("sim-gains-string", ["simulate", "--gains", "{g}/string.json"], ["gains", "string.json", "str"]),
    ("sim-gains-number", ["simulate", "--gains", "{g}/number.json"], ["gains", "number.json", "int"]),
    ("sim-gains-binary", ["simulate", "--gains", "{g}/binary.json"], ["gains", "binary.json", "binary"]),
    ("sim-gains-latin1", ["simulate", "--gains", "{g}/latin1.json"], ["gains", "latin1.json", "UTF-8"]),
    ("sim-gains-empty", ["simulate", "--gains", "{g}/empty.json"], ["gains", "empty.json", "no gains"]),
    ("sim-gains-empty-top", ["simulate", "--gains", "{g}/empty_top.json"], ["gains", "empty_top.json", "no gains"]),
    ("sim-gains-gains-list", ["simulate", "--gains", "{g}/gains_list.json"], ["gains", "gains_list.json"]),
    ("sim-gains-alpha-joint", ["simulate", "--gains", "{g}/alpha_joint.json"], ["gains.alpha", "[20.0, 10.0]", "single number"]),
    ("sim-gains-beta-joint", ["simulate", "--gains", "{g}/beta_joint.json"], ["gains.beta", "single number"]),
    ("sim-gains-nan", ["simulate", "--gains", "{g}/nan.json"], ["gains", "nan.json", "NaN"]),
    ("sim-gains-inf", ["simulate", "--gains", "{g}/inf.json"], ["gains.beta1", "inf"]),
    ("sim-gains-nested", ["simulate", "--gains", "{g}/nested.json"], ["gains.kappa1", "[[1.0, 2.0]"]),
    ("sim-gains-emptylist", ["simulate", "--gains", "{g}/emptylist.json"], ["gains.kappa1", "[]"]),
    ("sim-gains-strings", ["simulate", "--gains", "{g}/strings.json"], ["gains.k1", "'15'"]),
    ("sim-gains-bool", ["simulate", "--gains", "{g}/bool.json"], ["gains.k1", "True"]),
    ("sim-gains-null", ["simulate", "--gains", "{g}/null.json"], ["gains.k1", "None"]),
    ("sim-gains-badjson", ["simulate", "--gains", "{g}/badjson.json"], ["gains", "badjson.json", "not valid JSON"]),
    ("sim-gains-joints3", ["simulate", "--gains", "{g}/joints3.json"], ["gains.kappa1", "per joint (2)"]),
    ("sim-gains-unknown", ["simulate", "--gains", "{g}/unknown.json"], ["gains.zeta", "unknown key"]),
    ("sim-gains-m-even", ["simulate", "--gains", "{g}/m_even.json"], ["gains.m", "8", "odd"]),
    ("sim-gains-m-float", ["simulate", "--gains", "{g}/m_float.json"], ["gains.m", "9.5"]),
    ("sim-gains-alpha1", ["simulate", "--gains", "{g}/alpha1_one.json"], ["gains.alpha1", "1.0", "(0, 1)"]),
    ("sim-gains-negative", ["simulate", "--gains", "{g}/negative.json"], ["gains.k0", "-0.5", "> 0"]),
    ("sim-gains-badtoml", ["simulate", "--gains", "{g}/bad.toml"], ["gains", "bad.toml", "TOML"]),
    ("sim-gains-missing", ["simulate", "--gains", "{g}/none.json"], ["gains", "none.json", "not found"]),
    ("sim-gains-dir", ["simulate", "--gains", "{g}"], ["gains", "not a file"]),
    # ---- simulate: config files
    ("sim-cfg-t-string", ["simulate", "--config", "{root}/sim_t_string.toml"], ["simulation.t_final", "'5'"]),
    ("sim-cfg-dt-bool", ["simulate", "--config", "{root}/sim_dt_bool.toml"], ["simulation.dt", "True"]),
    ("sim-cfg-q0-strings", ["simulate", "--config", "{root}/sim_q0_strings.toml"], ["simulation.q0", "'a'"]),
    ("sim-cfg-q0-nested", ["simulate", "--config", "{root}/sim_q0_nested.toml"], ["simulation.q0", "[[0.1]"]),
    ("sim-cfg-q0-empty", ["simulate", "--config", "{root}/sim_q0_empty.toml"], ["simulation.q0", "[]"]),
    ("sim-cfg-q0-nan", ["simulate", "--config", "{root}/sim_q0_nan.toml"], ["simulation.q0", "nan"]),
    ("sim-cfg-dtype", ["simulate", "--config", "{root}/sim_dtype.toml"], ["simulation.dtype", "float16", "float32"]),
    ("sim-cfg-save-every", ["simulate", "--config", "{root}/sim_save_every.toml"], ["simulation.save_every", "2.5"]),
    ("sim-cfg-controller-int", ["simulate", "--config", "{root}/sim_controller_int.toml"], ["simulation.controller", "3"]),
    ("sim-cfg-eps-inf", ["simulate", "--config", "{root}/sim_eps_inf.toml"], ["simulation.eps", "inf"]),
    ("sim-cfg-ref-nan", ["simulate", "--config", "{root}/ref_nan.toml"], ["reference.amplitude", "nan"]),
    ("sim-cfg-ref-len", ["simulate", "--config", "{root}/ref_len.toml"], ["reference.amplitude", "per joint (2)"]),
    ("sim-cfg-ref-string", ["simulate", "--config", "{root}/ref_string.toml"], ["reference.amplitude", "'big'"]),
    ("sim-cfg-ref-empty", ["simulate", "--config", "{root}/ref_empty.toml"], ["reference.phase", "[]"]),
    ("sim-cfg-dist-nan", ["simulate", "--config", "{root}/dist_nan.toml"], ["disturbance.amplitude", "nan"]),
    ("sim-cfg-dist-inf", ["simulate", "--config", "{root}/dist_inf.toml"], ["disturbance.value", "inf"]),
    ("sim-cfg-dist-axes", ["simulate", "--config", "{root}/dist_axes.toml"], ["disturbance.amplitude", "2 finite numbers"]),
    ("sim-cfg-dist-kind-int", ["simulate", "--config", "{root}/dist_kind_int.toml"], ["disturbance.kind", "3"]),
    ("sim-cfg-dist-ragged", ["simulate", "--config", "{root}/dist_nested_bad.toml"], ["disturbance.amplitude", "[[0.1]"]),
    ("sim-cfg-arm-nan", ["simulate", "--config", "{root}/arm_nan.toml"], ["arm.m1", "nan"]),
    ("sim-cfg-arm-list", ["simulate", "--config", "{root}/arm_list.toml"], ["arm.m1", "[1.0, 2.0]", "single number"]),
    ("sim-cfg-arm-string", ["simulate", "--config", "{root}/arm_string.toml"], ["arm.m1", "'heavy'"]),
    ("sim-cfg-arm-bool", ["simulate", "--config", "{root}/arm_bool.toml"], ["arm.g", "True"]),
    ("sim-cfg-planar-mismatch", ["simulate", "--config", "{root}/planar_mismatch.toml"], ["arm.length", "[1.0]"]),
    ("sim-cfg-gains-alpha-list", ["simulate", "--config", "{root}/gains_alpha_list.toml"], ["gains.alpha", "single number"]),
    ("sim-cfg-gains-m-string", ["simulate", "--config", "{root}/gains_m_string.toml"], ["gains.m", "'9'"]),
    ("sim-cfg-gains-nested", ["simulate", "--config", "{root}/gains_nested.toml"], ["gains.kappa1", "[[35.0, 35.0]]"]),
    ("sim-cfg-gains-empty-list", ["simulate", "--config", "{root}/gains_empty_list.toml"], ["gains.kappa2", "[]"]),
    ("sim-cfg-gains-bool", ["simulate", "--config", "{root}/gains_bool.toml"], ["gains.k1", "True"]),
    ("sim-cfg-gains-beta1-inf", ["simulate", "--config", "{root}/gains_beta1_inf.toml"], ["gains.beta1", "inf"]),
    ("sim-cfg-gains-len3", ["simulate", "--config", "{root}/gains_len3.toml"], ["gains.kappa4", "per joint (2)"]),
    ("sim-cfg-unknown-table", ["simulate", "--config", "{root}/unknown_table.toml"], ["plant", "unknown table"]),
    ("sim-cfg-top-level", ["simulate", "--config", "{root}/top_level_value.toml"], ["speed", "3"]),
    ("sim-cfg-bad-toml", ["simulate", "--config", "{root}/bad_toml.toml"], ["config", "bad_toml.toml", "TOML"]),
    ("sim-cfg-binary", ["simulate", "--config", "{root}/binary.toml"], ["config", "binary.toml", "binary"]),
    ("sim-cfg-dir", ["simulate", "--config", E], ["config", "existing", "not a file"]),
    ("sim-cfg-missing", ["simulate", "--config", "{root}/none.toml"], ["config", "none.toml", "not found"]),
    # ---- bounds
    ("bounds-theta-0", ["bounds", "--theta", "0"], ["theta", "0.0", "(0, 1]"]),
    ("bounds-theta-nan", ["bounds", "--theta", "nan"], ["theta", "nan"]),
    ("bounds-theta-2", ["bounds", "--theta", "2"], ["theta", "2.0"]),
    ("bounds-gains-list", ["bounds", "--gains", "{g}/list.json"], ["gains", "list.json"]),
    ("bounds-gains-alpha-joint", ["bounds", "--gains", "{g}/alpha_joint.json"], ["gains.alpha", "single number"]),
    ("bounds-gains-empty", ["bounds", "--gains", "{g}/empty.json"], ["gains", "empty.json", "no gains"]),
    ("bounds-gains-binary", ["bounds", "--gains", "{g}/binary.json"], ["gains", "binary.json"]),
    ("bounds-gains-inf", ["bounds", "--gains", "{g}/inf.json"], ["gains.beta1", "inf"]),
    ("bounds-config-alpha", ["bounds", "--config", "{root}/gains_alpha_list.toml"], ["gains.alpha", "single number"]),
    ("bounds-gains-dir", ["bounds", "--gains", E], ["gains", "not a file"]),
    # ---- reproduce
    ("repro-tfinal-nan", ["reproduce", "--out", E, "--t-final", "nan"], ["t_final", "nan"]),
    ("repro-tfinal-nonmultiple", ["reproduce", "--out", E, "--t-final", "0.0015"], ["t_final", "whole number"]),
    ("repro-tfinal-huge", ["reproduce", "--out", E, "--t-final", "1e7"], ["t_final", "steps"]),
    ("repro-dt-0", ["reproduce", "--out", E, "--dt", "0"], ["dt", "0.0"]),
    ("repro-eps-nan", ["reproduce", "--out", E, "--eps", "nan"], ["eps", "nan"]),
    ("repro-tol-nan", ["reproduce", "--out", E, "--tol", "nan"], ["tol", "nan"]),
    ("repro-save-every-0", ["reproduce", "--out", E, "--save-every", "0"], ["save_every", "0"]),
    ("repro-save-every-divide", ["reproduce", "--out", E, "--t-final", "0.5", "--save-every", "7"], ["save_every", "7"]),
    ("repro-out-file", ["reproduce", "--out", "{file}"], ["out", "afile.txt", "not a directory"]),
    ("repro-out-missing", ["reproduce", "--out", "{root}/missing/sub"], ["out", "missing", "does not exist"]),
    ("repro-gains-list", ["reproduce", "--out", E, "--gains", "{g}/list.json"], ["gains", "list.json"]),
    ("repro-gains-alpha", ["reproduce", "--out", E, "--gains", "{g}/alpha_joint.json"], ["gains.alpha"]),
    ("repro-dtype", ["reproduce", "--dtype", "x"], ["--dtype", "'x'"]),
    # ---- montecarlo
    ("mc-tfinal-nan", ["montecarlo", "--out", E, "--t-final", "nan"], ["t_final", "nan"]),
    ("mc-tfinal-huge", ["montecarlo", "--out", E, "--t-final", "1e7"], ["t_final", "steps"]),
    ("mc-tfinal-nonmultiple", ["montecarlo", "--out", E, "--t-final", "0.0015"], ["t_final", "whole number"]),
    ("mc-sample-steps", ["montecarlo", "--out", E, "--n", "100000000", "--t-final", "100000"], ["n", "sample-steps"]),
    ("mc-memory", ["montecarlo", "--out", E, "--n", "4000000000", "--t-final", "0.001"], ["n", "GiB"]),
    ("mc-dt-unstable", ["montecarlo", "--out", E, "--t-final", "0.5", "--dt", "0.01"], ["dt", "0.01", "dt <="]),
    ("mc-tol-nan", ["montecarlo", "--out", E, "--tol", "nan"], ["tol", "nan"]),
    ("mc-n-0", ["montecarlo", "--out", E, "--n", "0"], ["n", "0"]),
    ("mc-n-huge", ["montecarlo", "--out", E, "--n", "10000000000"], ["n", "10000000000"]),
    ("mc-seed-neg", ["montecarlo", "--out", E, "--seed", "-1"], ["seed", "-1"]),
    ("mc-seed-huge", ["montecarlo", "--out", E, "--seed", "99999999999"], ["seed", "99999999999"]),
    ("mc-chunk-0", ["montecarlo", "--out", E, "--chunk", "0"], ["chunk", "0"]),
    ("mc-block-0", ["montecarlo", "--out", E, "--block", "0"], ["block", "0"]),
    ("mc-model-error-nan", ["montecarlo", "--out", E, "--model-error", "nan"], ["model_error", "nan"]),
    ("mc-model-error-100", ["montecarlo", "--out", E, "--model-error", "100"], ["model_error", "100"]),
    ("mc-family", ["montecarlo", "--out", E, "--family", "gusts"], ["family", "gusts", "allowed"]),
    ("mc-family-step-pulse", ["montecarlo", "--out", E, "--family", "step", "pulse"], ["family", "step"]),
    ("mc-arm-planar1000", ["montecarlo", "--out", E, "--arm", "planar:1000"], ["arm", "planar:1000"]),
    ("mc-controller", ["montecarlo", "--out", E, "--controller", "nope"], ["controller", "nope"]),
    ("mc-control-period-multiple", ["montecarlo", "--out", E, "--control-period", "0.0015"], ["control.period", "0.0015", "multiple"]),
    ("mc-delay-ticks-negative", ["montecarlo", "--out", E, "--control-period", "0.002", "--delay-ticks", "-1"], ["control.delay_ticks", "-1"]),
    ("mc-velocity-kalman", ["montecarlo", "--out", E, "--velocity", "kalman"], ["--velocity", "kalman"]),
    ("sweep-periods-multiple", ["sweep", "--out", E, "--sweep", "period", "--periods", "0.0015"], ["periods", "0.0015", "multiple"]),
    ("sweep-delays-negative", ["sweep", "--out", E, "--sweep", "period", "--delays", "-1"], ["delays", "-1"]),
    ("sweep-period-control-period", ["sweep", "--out", E, "--sweep", "period", "--control-period", "0.002"], ["control-period", "--periods"]),
    ("mc-gains-string", ["montecarlo", "--out", E, "--gains", "{g}/string.json"], ["gains", "string.json"]),
    ("mc-out-file", ["montecarlo", "--out", "{file}"], ["out", "afile.txt", "not a directory"]),
    ("mc-out-missing", ["montecarlo", "--out", "{root}/missing/a/b"], ["out", "missing", "does not exist"]),
    ("mc-cfg-n-string", ["montecarlo", "--out", E, "--config", "{root}/mc_n_string.toml"], ["n", "'10'"]),
    ("mc-cfg-tol-bool", ["montecarlo", "--out", E, "--config", "{root}/mc_tol_bool.toml"], ["tol", "True"]),
    ("mc-cfg-controllers-int", ["montecarlo", "--out", E, "--config", "{root}/mc_controllers_int.toml"], ["controllers", "5"]),
    ("mc-cfg-scen-q0-len", ["montecarlo", "--out", E, "--config", "{root}/scen_q0_len.toml"], ["scenarios.q0", "per joint (2)"]),
    ("mc-cfg-scen-noise-nan", ["montecarlo", "--out", E, "--config", "{root}/scen_noise_nan.toml"], ["noise_q", "nan"]),
    ("mc-cfg-scen-box-string", ["montecarlo", "--out", E, "--config", "{root}/scen_box_string.toml"], ["q0_low", "'a'"]),
    ("mc-cfg-scen-families-int", ["montecarlo", "--out", E, "--config", "{root}/scen_families_int.toml"], ["families", "3"]),
    ("mc-cfg-dtype", ["montecarlo", "--out", E, "--config", "{root}/sim_dtype.toml"], ["simulation.dtype", "float16"]),
    ("mc-resume-n", ["montecarlo", "--resume", "{root}/study", "--n", "16"], ["n", "16", "conflicts", "n = 8"]),
    ("mc-resume-seed", ["montecarlo", "--resume", "{root}/study", "--seed", "3"], ["seed", "3", "conflicts"]),
    ("mc-resume-tfinal", ["montecarlo", "--resume", "{root}/study", "--t-final", "0.2"], ["t-final", "0.2", "conflicts"]),
    ("mc-resume-dtype", ["montecarlo", "--resume", "{root}/study", "--dtype", "float32"], ["dtype", "float32", "conflicts"]),
    ("mc-resume-controller", ["montecarlo", "--resume", "{root}/study", "--controller", "ctpd"], ["controller", "ctpd", "conflicts"]),
    ("mc-resume-out", ["montecarlo", "--resume", "{root}/study", "--out", E], ["out", "existing", "conflicts"]),
    ("mc-resume-corrupt", ["montecarlo", "--resume", "{root}/runjson_corrupt"], ["resume", "run.json", "not valid JSON"]),
    ("mc-resume-list", ["montecarlo", "--resume", "{root}/runjson_list"], ["resume", "run.json", "corrupt"]),
    ("mc-resume-keys", ["montecarlo", "--resume", "{root}/runjson_keys"], ["resume", "run.json", "corrupt"]),
    ("mc-resume-binary", ["montecarlo", "--resume", "{root}/runjson_binary"], ["resume", "run.json", "binary"]),
    ("mc-resume-missing", ["montecarlo", "--resume", "{root}/nowhere"], ["resume", "nowhere"]),
    ("mc-resume-file", ["montecarlo", "--resume", "{file}"], ["resume", "afile.txt"]),
    ("mc-resume-no-runjson", ["montecarlo", "--resume", E], ["resume", "existing", "run.json"]),
    ("mc-foreign-study", ["montecarlo", "--out", "{root}/foreign", "--n", "8", "--t-final", "0.1"], ["foreign", "different study"]),
    ("mc-manifest-corrupt", ["montecarlo", "--out", "{root}/manifest_corrupt", "--t-final", "0.1"], ["study.json", "corrupt"]),
    ("mc-manifest-list", ["montecarlo", "--out", "{root}/manifest_list", "--t-final", "0.1"], ["study.json", "corrupt"]),
    ("mc-chunk-is-dir", ["montecarlo", "--out", "{root}/chunk_is_dir", "--t-final", "0.1"], ["chunk_00000.npz", "directory"]),
    # ---- sweep
    ("sweep-q1-order", ["sweep", "--out", E, "--q1", "1", "-1", "3"], ["q1", "low must be <= high"]),
    ("sweep-q1-nan", ["sweep", "--out", E, "--q1", "-1", "1", "nan"], ["q1", "nan"]),
    ("sweep-q1-inf", ["sweep", "--out", E, "--q1", "-1", "inf", "3"], ["q1", "inf"]),
    ("sweep-q1-fraction", ["sweep", "--out", E, "--q1", "-1", "1", "2.5"], ["q1", "2.5", "integer"]),
    ("sweep-q1-zero", ["sweep", "--out", E, "--q1", "-1", "1", "0"], ["q1", "integer >= 1"]),
    ("sweep-q1-flat", ["sweep", "--out", E, "--q1", "0", "0", "5"], ["q1", "low == high"]),
    ("sweep-grid-huge", ["sweep", "--out", E, "--q1", "-1", "1", "100000", "--q2", "-1", "1", "100000"], ["q1/q2", "GiB"]),
    ("sweep-dq0-nan", ["sweep", "--out", E, "--dq0", "nan", "0"], ["dq0", "nan"]),
    ("sweep-tfinal-inf", ["sweep", "--out", E, "--t-final", "inf"], ["t_final", "inf"]),
    ("sweep-tfinal-nonmultiple", ["sweep", "--out", E, "--t-final", "0.0015"], ["t_final", "whole number"]),
    ("sweep-tol-neg", ["sweep", "--out", E, "--tol=-1"], ["tol", "-1.0"]),
    ("sweep-out-file", ["sweep", "--out", "{file}"], ["out", "afile.txt"]),
    ("sweep-arm-planar-joints", ["sweep", "--out", E, "--arm", "planar:3", "--joints", "1", "4"], ["joints", "[1, 4]", "1 … 3"]),
    ("sweep-arm-planar-same-joint", ["sweep", "--out", E, "--arm", "planar:3", "--joints", "2", "2"], ["joints", "two different"]),
    ("sweep-dt-unstable", ["sweep", "--out", E, "--dt", "0.01"], ["dt", "0.01"]),
    ("sweep-chunk-0", ["sweep", "--out", E, "--chunk", "0"], ["chunk", "0"]),
    ("sweep-q1-two-values", ["sweep", "--out", E, "--q1", "-1", "1"], ["--q1"]),
    # ---- tune
    ("tune-out-file", ["tune", "--out", "{file}"], ["out", "afile.txt"]),
    ("tune-out-missing", ["tune", "--out", "{root}/missing/t"], ["out", "missing"]),
    ("tune-steps-0", ["tune", "--out", E, "--steps", "0"], ["steps", "0"]),
    ("tune-budget-0", ["tune", "--out", E, "--budget", "0"], ["budget", "0"]),
    ("tune-seed-neg", ["tune", "--out", E, "--seed", "-1"], ["seed", "-1"]),
    ("tune-baseline", ["tune", "--out", E, "--baseline", "annealing"], ["baseline", "annealing"]),
    ("tune-cfg-bool-string", ["tune", "--out", E, "--config", "{root}/tune_bool_string.toml"], ["tune.tune_exponents", "'yes'", "true or false"]),
    ("tune-cfg-fresh-int", ["tune", "--out", E, "--config", "{root}/tune_fresh_int.toml"], ["tune.fresh_batches", "1"]),
    ("tune-cfg-dt", ["tune", "--out", E, "--config", "{root}/tune_dt.toml"], ["objective.dt", "0.01", "dt <="]),
    ("tune-cfg-t-nan", ["tune", "--out", E, "--config", "{root}/tune_t_nan.toml"], ["objective.t_final", "nan"]),
    ("tune-cfg-t-multiple", ["tune", "--out", E, "--config", "{root}/tune_t_multiple.toml"], ["objective.t_final", "whole number"]),
    ("tune-cfg-range-string", ["tune", "--out", E, "--config", "{root}/tune_range_string.toml"], ["tune.alpha1_range", "'a'"]),
    ("tune-cfg-train-float", ["tune", "--out", E, "--config", "{root}/tune_train_float.toml"], ["tune.train_size", "2.5"]),
    ("tune-cfg-unknown", ["tune", "--out", E, "--config", "{root}/tune_unknown.toml"], ["tune.foo", "unknown key"]),
    ("tune-cfg-gains-nan", ["tune", "--out", E, "--config", "{root}/tune_gains_nan.toml"], ["gains.k1", "nan"]),
    ("tune-cfg-eps0", ["tune", "--out", E, "--config", "{root}/tune_eps0.toml"], ["objective.eps", "0.0"]),
    ("tune-cfg-schedule", ["tune", "--out", E, "--config", "{root}/tune_schedule.toml"], ["tune.schedule", "sawtooth"]),
    ("tune-cfg-gradient-mode", ["tune", "--out", E, "--config", "{root}/tune_gradient_mode.toml"], ["tune.gradient_mode", "sideways", "forward, reverse"]),
    ("worst-case-gradient-mode", ["worst-case", "--out", E, "--gradient-mode", "sideways"], ["gradient-mode", "sideways"]),
    ("tune-cfg-seed-neg", ["tune", "--out", E, "--config", "{root}/tune_seed_neg.toml"], ["tune.seed", "-4"]),
    ("tune-no-out", ["tune"], ["--out"]),
    # ---- planar-example
    ("planar-arm-two-link", ["planar-example", "--out", E, "--arm", "two_link"], ["arm", "two_link", "planar"]),
    ("planar-arm-1000", ["planar-example", "--out", E, "--arm", "planar:1000"], ["arm", "planar:1000"]),
    ("planar-n-starts-0", ["planar-example", "--out", E, "--n-starts", "0"], ["n_starts", "0"]),
    ("planar-n-starts-huge", ["planar-example", "--out", E, "--n-starts", "100000"], ["n_starts", "100000"]),
    ("planar-out-file", ["planar-example", "--out", "{file}"], ["out", "afile.txt"]),
    ("planar-tfinal-nan", ["planar-example", "--out", E, "--t-final", "nan"], ["t_final", "nan"]),
    ("planar-tfinal-huge", ["planar-example", "--out", E, "--t-final", "1e7"], ["t_final", "steps"]),
    ("planar-dt-unstable", ["planar-example", "--out", E, "--dt", "0.01"], ["dt", "0.01"]),
    ("planar-gains-joints2", ["planar-example", "--out", E, "--gains", "{g}/joints2.json"], ["gains.kappa1", "per joint (3)"]),
    ("planar-cfg-ref-nan", ["planar-example", "--out", E, "--config", "{root}/ref_nan.toml"], ["reference.amplitude", "nan"]),
    # ---- more, across commands
    ("sim-ctpd-nan", ["simulate", "--config", "{root}/ctpd_nan.toml"], ["gains.kp", "nan"]),
    ("sim-ctpd-joints", ["simulate", "--config", "{root}/ctpd_joints.toml"], ["gains.kp", "per joint (2)"]),
    ("sim-gains-deep", ["simulate", "--gains", "{g}/deep.json"], ["gains", "deep.json", "JSON"]),
    ("sim-out-long-name", ["simulate", "--out", E + "/" + "a" * 300 + ".npz"], ["out", "255"]),
    ("repro-dt-unstable", ["reproduce", "--out", E, "--t-final", "0.5", "--dt", "0.01"], ["dt", "0.01", "dt <="]),
    ("mc-block-huge", ["montecarlo", "--out", E, "--block", "1000000000"], ["block", "GiB"]),
    ("mc-multisine-huge", ["montecarlo", "--out", E, "--config", "{root}/multisine_huge.toml"], ["multisine_components", "100000"]),
    ("mc-cfg-out-int", ["montecarlo", "--config", "{root}/mc_out_int.toml"], ["montecarlo.out", "5"]),
    ("mc-other-finished", ["montecarlo", "--out", "{root}/finished", "--n", "8", "--seed", "2",
                           "--t-final", "0.1"], ["finished", "another finished study", "seed"]),
    ("mc-restored-n", ["montecarlo", "--resume", "{root}/restored_bad_n"], ["n (restored from", "run.json", "'abc'"]),
    ("mc-restored-plots", ["montecarlo", "--resume", "{root}/restored_bad_plots"], ["plots (restored from", "'yes'"]),
    ("mc-restored-config", ["montecarlo", "--resume", "{root}/restored_bad_config"], ["config (restored from", "not found"]),
    ("sweep-block-huge", ["sweep", "--out", E, "--block", "100000000"], ["block", "GiB"]),
    ("tune-mn-pairs", ["tune", "--out", E, "--config", "{root}/tune_mn.toml"], ["gains.m", "8"]),
    ("tune-baselines-int", ["tune", "--out", E, "--config", "{root}/tune_baselines_int.toml"], ["tune.baselines", "5"]),
    ("tune-steps-huge", ["tune", "--out", E, "--steps", "1000000000000"], ["steps", "sample-steps"]),
    ("tune-budget-seconds", ["tune", "--out", E, "--budget-seconds", "nan"], ["budget_seconds", "nan"]),
    ("no-command", [], ["a command is required"]),
    ("sim-q0-beyond-bound", ["simulate", "--q0", "500", "0"], ["q0", "500.0", "100 rad"]),
    ("sweep-grid-beyond-bound", ["sweep", "--out", E, "--q1", "200", "1000", "3"], ["q1", "100 rad"]),
    ("mc-box-beyond-bound", ["montecarlo", "--out", E, "--config", "{root}/scen_big_box.toml"], ["q0_low/q0_high", "200.0"]),
    ("mc-noise-inf", ["montecarlo", "--out", E, "--config", "{root}/scen_noise_inf.toml"], ["noise_dq", "inf"]),
    ("unknown-command", ["simulat"], ["simulat"]),
    # ---- bench
    ("bench-out-dir", ["bench", "--out", E], ["out", "existing", "directory"]),
    ("bench-out-missing", ["bench", "--out", "{root}/missing/b.json"], ["out", "missing"]),
    ("bench-out-suffix", ["bench", "--out", E + "/b.txt"], ["out", "b.txt", ".json"]),
    ("bench-dtype", ["bench", "--dtype", "float16"], ["--dtype", "float16"]),
    ("bench-unknown-flag", ["bench", "--fast"], ["--fast"]),
    ("bench-rounds-zero", ["bench", "--xla-flags", "--rounds", "0"], ["rounds", "0", ">= 1"]),
    ("bench-rounds-float", ["bench", "--xla-flags", "--rounds", "1.5"], ["--rounds", "1.5"]),
]

#: jitted programs of the package that must never compile for refused input
PROGRAMS = ("simulate", "block", "draw", "rollout", "energy", "objective", "loss", "metrics",
            "scan", "while", "step", "evaluate")


@pytest.fixture(scope="module")
def compiled():
    from jax import monitoring

    names = []

    def listener(event, duration, **kw):
        if event.endswith("jaxpr_trace_duration"):
            names.append(str(kw.get("fun_name", "")))

    monitoring.register_event_duration_secs_listener(listener)
    yield names
    monitoring.unregister_event_duration_listener(listener)


ERROR_LINE = re.compile(r"^ftdo: error: \S.* = .+: .+$|^ftdo: error: argument .+$|"
                        r"^ftdo: error: (unrecognized arguments|the following arguments|"
                        r"a command is required).+$")


def test_the_table_is_large_and_ids_unique():
    ids = [c[0] for c in CASES]
    assert len(ids) >= 100 and len(set(ids)) == len(ids)
    for cmd in ("simulate", "bounds", "reproduce", "montecarlo", "sweep", "tune",
                "planar-example", "bench"):
        assert sum(c[1][:1] == [cmd] for c in CASES) >= 4, cmd


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_hostile_command_line(case, world, capsys, compiled):
    _, argv, needles = case
    argv = [_fill(a, world) for a in argv]
    before = _snapshot(world)
    del compiled[:]
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse
        rc = exc.code
    out, err = capsys.readouterr()
    assert rc == 2, (rc, err)
    assert "Traceback" not in err and "Traceback" not in out
    lines = err.splitlines()
    assert len(lines) == 1, err
    line = lines[0]
    assert ERROR_LINE.match(line), line
    for needle in needles:
        assert _fill(needle, world) in line, (needle, line)
    assert _snapshot(world) == before, "a refused command changed a file"
    ours = [n for n in compiled if any(p in n.lower() for p in PROGRAMS)]
    assert not ours, f"compiled before refusing: {ours}"


# --------------------------------------------------------------------------- library


def _lib_cases():
    import jax

    from ftdo_jax import Gains, PlanarArm, TwoLinkArm, simulate
    from ftdo_jax.arm import check_arm
    from ftdo_jax.config import load_gains_file
    from ftdo_jax.gains import gains_from_dict, validate_gains
    from ftdo_jax.planar import default_planar_arm
    from ftdo_jax.scenarios import Scenario, ScenarioConfig, draw_scenarios, simulate_scenario
    from ftdo_jax.study import ChunkStore, LoopSpec, StudySpec, run_study

    nan = float("nan")
    key = jax.random.PRNGKey(0)
    three = default_planar_arm(3)
    fake = Scenario(q0=np.zeros(3), dq0=np.zeros(3), plant=three, disturbance=None,
                    noise_key=None, noise_q=0.0, noise_dq=0.0, tau_max=math.inf)

    def study(**kw):
        loop = kw.pop("loop", {})
        return lambda: run_study(StudySpec(loop=LoopSpec(**{"t_final": 0.1, **loop}),
                                           **{"n": 4, **kw}))

    return [
        ("simulate-q0-nan", lambda: simulate(TwoLinkArm(), q0=[nan, 0.0], t_final=0.1), "q0"),
        ("simulate-dq0-inf", lambda: simulate(TwoLinkArm(), dq0=[0.0, math.inf], t_final=0.1), "dq0"),
        ("simulate-nonmultiple", lambda: simulate(TwoLinkArm(), t_final=0.0015), "t_final"),
        ("simulate-huge", lambda: simulate(TwoLinkArm(), t_final=1e7), "t_final"),
        ("simulate-planar-alpha", lambda: simulate(three, Gains(alpha=(1.0, 2.0, 3.0)).for_joints(3),
                                                   q0=[0.1] * 3, t_final=0.1), "gains.alpha"),
        ("study-n-neg", study(n=-1), "n"),
        ("study-n-huge", study(n=2**33), "n"),
        ("study-seed-neg", study(seed=-1), "seed"),
        ("study-chunk-0", study(chunk=0), "chunk"),
        ("study-block-0", study(block=0), "block"),
        ("study-tfinal-nan", study(loop={"t_final": nan}), "t_final"),
        ("study-tfinal-nonmultiple", study(loop={"t_final": 0.0015}), "t_final"),
        ("study-dt-unstable", study(loop={"dt": 0.01}), "dt"),
        ("study-tol-nan", study(loop={"tol": nan}), "tol"),
        ("study-eps-neg", study(loop={"eps": -1.0}), "eps"),
        ("study-controller", study(loop={"controller": "pid"}), "controller"),
        ("study-planar-gains", study(model=three, gains=Gains()), "gains.kappa1"),
        ("study-planar-box", study(model=three, scenarios=ScenarioConfig(q0=(0.1, 0.2))), "scenarios.q0"),
        ("study-model-negative", study(model=TwoLinkArm(m1=-1.0)), "m1"),
        ("study-planar1000", study(model=default_planar_arm(1000)), "model"),
        ("study-gains-type", study(gains={"k1": 1.0}), "gains"),
        ("study-spec-type", lambda: run_study({"n": 4}), "spec"),
        ("draw-n-neg", lambda: draw_scenarios(key, -1), "n"),
        ("draw-n-float", lambda: draw_scenarios(key, 2.5), "n"),
        ("draw-start-neg", lambda: draw_scenarios(key, 4, start=-1), "start"),
        ("draw-start-overflow", lambda: draw_scenarios(key, 4, start=2**32 - 2), "start"),
        ("draw-config", lambda: draw_scenarios(key, 4, "sinusoid"), "scenarios"),
        ("draw-arm", lambda: draw_scenarios(key, 4, nominal_arm=TwoLinkArm(m1=-1.0)), "m1"),
        ("draw-dtype", lambda: draw_scenarios(key, 4, dtype="float16"), "dtype"),
        ("draw-planar-box", lambda: draw_scenarios(key, 4, ScenarioConfig(q0=(0.1, 0.2)), three), "q0"),
        ("scenario-planar-model", lambda: simulate_scenario(fake, t_final=0.1), "model"),
        ("validate-alpha-joint", lambda: validate_gains(Gains(alpha=(1.0, 2.0))), "gains.alpha"),
        ("validate-beta1-inf", lambda: validate_gains(Gains(beta1=math.inf)), "gains.beta1"),
        ("validate-kappa-empty", lambda: validate_gains(Gains(kappa1=())), "gains.kappa1"),
        ("from-dict-nested", lambda: gains_from_dict({"k1": [[1.0, 2.0]]}), "gains.k1"),
        ("from-dict-string", lambda: gains_from_dict({"k1": "x"}), "gains.k1"),
        ("from-dict-list", lambda: gains_from_dict([1, 2]), "gains"),
        ("scenario-noise-nan", lambda: ScenarioConfig(noise_q=nan), "noise_q"),
        ("planar-arm-nan", lambda: check_arm(
            PlanarArm(mass=(nan,), length=(1.0,), com=(0.5,), inertia=(0.1,))), "arm.mass"),
        ("load-gains-list", lambda: load_gains_file(_LIB_ROOT[0] / "gains" / "list.json"), "gains"),
        ("store-manifest-corrupt", lambda: ChunkStore(
            _LIB_ROOT[0] / "manifest_corrupt" / "chunks" / "bfttc_ftdo", {"n": 1}), "study.json"),
        ("store-chunk-dir", lambda: ChunkStore(
            _LIB_ROOT[0] / "chunk_is_dir" / "chunks" / "bfttc_ftdo", {"n": 1}), "chunk_00000"),
        ("store-foreign", lambda: ChunkStore(
            _LIB_ROOT[0] / "foreign" / "chunks" / "bfttc_ftdo", {"n": 1}), "different study"),
    ]


_LIB_ROOT: list = []
LIB_IDS = [c[0] for c in _lib_cases()]


@pytest.mark.parametrize("idx", range(len(LIB_IDS)), ids=LIB_IDS)
def test_hostile_library_call(idx, world, capsys, compiled):
    _LIB_ROOT[:] = [world]
    name, call, needle = _lib_cases()[idx]
    before = _snapshot(world)
    del compiled[:]
    with pytest.raises(ConfigError) as info:
        call()
    msg = str(info.value)
    assert "\n" not in msg and needle in msg, msg
    assert re.match(r"^\S.* = .+: .+$", msg), msg
    assert _snapshot(world) == before
    ours = [n for n in compiled if any(p in n.lower() for p in PROGRAMS)]
    assert not ours, f"compiled before refusing: {ours}"


# --------------------------------------------------------------------------- warnings and JSON


def test_suspicious_but_legal_values_warn_in_one_line_and_run(capsys):
    rc = main(["simulate", "--t-final", "0.05", "--tol", "0", "--json"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    lines = err.splitlines()
    assert any(line.startswith("ftdo: warning: tol = 0") for line in lines), err
    assert any("observer_rms from t >= t_obs" in line and "read NaN" in line
               for line in lines), err
    assert all(line.startswith("ftdo: warning:") for line in lines), err
    report = json.loads(out, parse_constant=lambda c: pytest.fail(f"{c} in --json output"))
    assert report["metrics"]["convergence_time"] is None  # +inf is written as null


def test_eps_zero_under_grad_warns(monkeypatch):
    import importlib

    import jax

    from ftdo_jax import Gains, TwoLinkArm
    from ftdo_jax.validate import InputWarning

    class Stop(Exception):
        pass

    def stop(*a, **k):  # the warning comes before the rollout; no need to compile it
        raise Stop

    sim = importlib.import_module("ftdo_jax.simulate")
    monkeypatch.setattr(sim, "_simulate", stop)
    monkeypatch.setattr(sim, "_single_rollout_jit", lambda: stop)

    def cost(g):
        return sim.simulate(TwoLinkArm(), g, t_final=0.01, eps=0.0).q[-1, 0]

    with pytest.warns(InputWarning, match="eps = 0 under differentiation"), pytest.raises(Stop):
        jax.grad(cost)(Gains())
    with warnings.catch_warnings():
        warnings.simplefilter("error", InputWarning)
        with pytest.raises(Stop):  # eps > 0: no warning
            jax.grad(lambda g: sim.simulate(TwoLinkArm(), g, t_final=0.01).q[-1, 0])(Gains())
        with pytest.raises(Stop):  # eps = 0 without differentiation: no warning
            sim.simulate(TwoLinkArm(), Gains(), t_final=0.01, eps=0.0)


def test_library_defaults_follow_the_arms_joint_count():
    from ftdo_jax.planar import default_planar_arm
    from ftdo_jax.study import StudySpec

    spec = StudySpec(model=default_planar_arm(3), n=4).checked()
    assert np.shape(spec.gains.kappa4) == (3,) and np.shape(spec.reference.amplitude) == (3,)
    fp = StudySpec(model=default_planar_arm(3), n=4).fingerprint()
    assert fp == spec.fingerprint()  # the fingerprint sees the same defaults
    assert len(fp["reference"]["amplitude"]) == 3


@pytest.mark.parametrize("argv", [
    ["simulate", "--t-final", "nan"],
    ["montecarlo", "--resume", "{root}/study", "--n", "16", "--seed", "3"],
], ids=["simulate-nan", "resume-conflict"])
def test_hostile_in_a_fresh_process(argv, world):
    import subprocess
    import sys

    before = _snapshot(world)
    p = subprocess.run([sys.executable, "-m", "ftdo_jax", *[_fill(a, world) for a in argv]],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.splitlines()
    assert len(lines) == 1 and ERROR_LINE.match(lines[0]) and "Traceback" not in p.stderr, p.stderr
    assert _snapshot(world) == before
