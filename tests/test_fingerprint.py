"""The bit-identity fingerprint of the reference runs: wall-clock timings are
not results, every array of a study is."""

import json

import numpy as np
from ftdo_jax.experiments.fingerprint import added, compare, file_fingerprint


def test_fingerprint_ignores_timings_and_sees_every_bit(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for d, seconds in ((a, 1.0), (b, 2.0)):
        d.mkdir()
        (d / "metrics.json").write_text(json.dumps({"rmse": 0.25, "timing_s": {"total": seconds}}))
    assert not compare(file_fingerprint("reproduce", a), file_fingerprint("reproduce", b))
    x = np.linspace(0.0, 1.0, 5)
    np.savez(a / "samples.npz", ise=x, q0=x)
    np.savez(b / "samples.npz", ise=np.nextafter(x, 2.0), q0=x)  # one unit in the last place
    assert compare(file_fingerprint("montecarlo", a), file_fingerprint("montecarlo", b)) == [
        "montecarlo/ise"]
    np.savez(b / "samples.npz", ise=x, q0=x, rmse_ss=x)  # a metric added: no difference
    fa, fb = file_fingerprint("montecarlo", a), file_fingerprint("montecarlo", b)
    assert not compare(fa, fb) and added(fa, fb) == ["montecarlo/rmse_ss"]
    assert compare(fb, fa) == ["montecarlo/rmse_ss"]  # a metric removed: a difference
