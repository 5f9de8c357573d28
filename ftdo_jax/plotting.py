"""Plots of single trajectories (matplotlib, Agg backend, PNG)."""

from __future__ import annotations

import numpy as np


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend (files only, no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_trajectory(traj, path, *, title: str = "", t5: float | None = None) -> str:
    """Four panels: tracking, error, torque, ω and ω̂. Writes a PNG at ``path``."""
    plt = pyplot()
    t = np.asarray(traj.t)
    q, qr = np.asarray(traj.q), np.asarray(traj.q_ref)
    tau, om, omh = np.asarray(traj.tau), np.asarray(traj.omega), np.asarray(traj.omega_hat)
    n = q.shape[1]
    fig, ax = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    for j in range(n):
        c = f"C{j}"
        ax[0, 0].plot(t, qr[:, j], "--", color=c, lw=1, label=f"$q_{{d{j + 1}}}$")
        ax[0, 0].plot(t, q[:, j], color=c, lw=1.2, label=f"$q_{j + 1}$")
        ax[0, 1].plot(t, q[:, j] - qr[:, j], color=c, label=f"$e_{{1,{j + 1}}}$")
        ax[1, 0].plot(t, tau[:, j], color=c, label=rf"$\tau_{j + 1}$")
        ax[1, 1].plot(t, om[:, j], color=c, lw=1.5, alpha=0.6, label=rf"$\omega_{j + 1}$")
        ax[1, 1].plot(t, omh[:, j], "--", color=c, lw=1, label=rf"$\hat\omega_{j + 1}$")
    if t5 is not None:
        ax[0, 1].axvline(t5, color="k", ls=":", lw=1, label=f"$T_5$ = {t5:.3g} s")
    ax[0, 0].set_ylabel("angle [rad]")
    ax[0, 1].set_ylabel("tracking error [rad]")
    ax[1, 0].set_ylabel("torque [N m]")
    ax[1, 1].set_ylabel(r"uncertainty [rad/s$^2$]")
    for a in ax.flat:
        a.grid(alpha=0.3)
        a.legend(fontsize=8, ncol=2)
    for a in ax[1]:
        a.set_xlabel("t [s]")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)
