"""Regenerate the notebooks' sources: ``python notebooks/_build.py`` (then execute them)."""

import nbformat as nbf

HEADER = "import numpy as np\nimport matplotlib.pyplot as plt\nimport formation_jax as fj\n%matplotlib inline"


def nb(cells):
    book = nbf.v4.new_notebook()
    book.cells = [nbf.v4.new_markdown_cell(c[3:]) if c.startswith("md:") else nbf.v4.new_code_cell(c) for c in cells]
    book.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    return book


paper = nb(
    [
        "md:# 01 — The paper's example (Section 5)\n\nSix spacecraft on a 3x2 directed mesh in the Hill frame, "
        "the leader on a GCO of d = 5 km, offsets [10,0,0] and [0,20,0] km, the paper gains, one orbit.",
        HEADER,
        'sc = fj.paper_sff(shape=(3, 2), model="nonlinear")\nx0 = sc.initial_state(seed=0)\n'
        "traj = fj.simulate(sc.network, x0, sc.gains)\nprint(sc.graph, '| steps:', int(traj.num_steps), "
        "'| c_N =', round(fj.amplification(traj), 4))",
        "md:## Controls and position errors of followers 1 and 2",
        "from formation_jax.plotting import plot_errors\nfig, (a, b) = plt.subplots(1, 2, figsize=(13, 4))\n"
        "plot_errors(a, b, traj)",
        "md:## 3-D trajectories of the six spacecraft, from several viewing angles",
        "from formation_jax.plotting import plot_paths\nfig = plt.figure(figsize=(15, 4.5))\n"
        "for k, (elev, azim) in enumerate([(25, -60), (90, -90), (0, 0), (0, -90)]):\n"
        "    ax = fig.add_subplot(1, 4, k + 1, projection='3d')\n    plot_paths(ax, traj, elev=elev, azim=azim)\n"
        "    ax.set_title(f'elev {elev}, azim {azim}')",
        "md:## The checks of Theorem 1: Hurwitz F_d and the contractivity margin of matrix N",
        "g = sc.gains\nmargin, eps = fj.contractivity_margin(g)\nprint('spectral abscissa of F_d:', fj.spectral_abscissa(g))\n"
        "print('contractivity margin:', margin, 'at eps =', eps)\n"
        "eps_grid = np.logspace(-8, 1, 60)\nm = [fj.contractivity_margin(g, eps=[e])[0] for e in eps_grid]\n"
        "plt.semilogx(eps_grid, m); plt.xlabel('eps'); plt.ylabel('min |Re eig N(eps)|'); plt.grid(alpha=.3)",
        "md:## What changes when the check fails\n\nWith weak damping (Rbar = 0.5 I) F_d is still Hurwitz but N has "
        "eigenvalues on the imaginary axis for every eps: the sufficient condition fails. The network still "
        "converges here (the check is sufficient, not necessary), but more slowly and with larger transients.",
        "weak = fj.Gains(g.K, g.Jbar, 0.5 * np.eye(3))\nprint('abscissa', fj.spectral_abscissa(weak), '| margin', "
        "fj.contractivity_margin(weak)[0])\nweak_traj = fj.simulate(sc.network, x0, weak)\n"
        "for tr, name in ((traj, 'paper gains'), (weak_traj, 'Rbar = 0.5 I')):\n"
        "    e = np.linalg.norm(np.asarray(tr.q_err), axis=-1).max(axis=1)\n"
        "    plt.semilogy(np.asarray(tr.t), e, label=f'{name}, c_N = {fj.amplification(tr):.2f}')\n"
        "plt.xlabel('t [h]'); plt.ylabel('max_i |q error| [km]'); plt.legend(); plt.grid(alpha=.3)",
    ]
)

scal = nb(
    [
        "md:# 02 — Scalability (ideal communication) and the z-t view\n\nc_N against N for chains and 2-D meshes, "
        "with the acceleration loop solved exactly. (Delayed, sampled and estimated communication are not "
        "implemented yet; see the project's issues.)",
        HEADER,
        "rows = []\nfor shape in [(10,), (100,), (1000,), (4, 4), (16, 16), (48, 48)]:\n"
        "    sc = fj.paper_sff(shape, model='cw')\n"
        "    tr = fj.simulate(sc.network, sc.initial_state(1), sc.gains, t_final=6.0, num_saves=121, rtol=1e-7, "
        "atol=1e-7, save_controls=False)\n"
        "    rows.append((shape, sc.graph.num_agents, fj.amplification(tr)))\n    print(shape, rows[-1][1:])",
        "for D in (1, 2):\n    pts = [(n, c) for s, n, c in rows if len(s) == D]\n"
        "    plt.semilogx(*zip(*pts), 'o-', label=f'{D}-D mesh')\nplt.xlabel('N'); plt.ylabel('c_N'); "
        "plt.ylim(0, 2); plt.legend(); plt.grid(alpha=.3)",
        "md:## The field qt(z, t) along a chain of 200 agents\n\nz = i / (N - 1) is the mesh coordinate of "
        "[definition3]. With ideal communication every agent's error obeys the same LTI system, so the map is "
        "flat in z at each t up to the initial draws: no wave of amplification travels down the chain.",
        "sc = fj.paper_sff((200,), model='cw')\ntr = fj.simulate(sc.network, sc.initial_state(2), sc.gains, "
        "t_final=6.0, num_saves=241, save_controls=False)\n"
        "E = np.linalg.norm(np.asarray(tr.q_err), axis=-1)\n"
        "plt.imshow(np.log10(E.T + 1e-12), aspect='auto', origin='lower', extent=[0, 6, 0, 1], cmap='viridis')\n"
        "plt.colorbar(label='log10 |qt| [km]'); plt.xlabel('t [h]'); plt.ylabel('z')",
        "md:## The separable time factor T(t) of [eq:second-order] and the matrix B of [eq:lyapanovEq]",
        "g = fj.paper_gains()\nK, J, R = (np.asarray(getattr(g, k)) for k in ('K', 'Jbar', 'Rbar'))\n"
        "F1, F2 = K, -(J - R)\nB = np.block([[np.zeros((3, 3)), np.eye(3)], [-F1, -F2]])\n"
        "print('eig B:', np.round(np.linalg.eigvals(B), 4))\n"
        "# Lyapunov check of the paper: V = y1'K y1/2 + y2'y2/2 gives dV/dt = y2'(J - R)y2 <= 0\n"
        "P = np.block([[K, np.zeros((3, 3))], [np.zeros((3, 3)), np.eye(3)]])\n"
        "print('max eig of sym(P B):', np.linalg.eigvalsh(0.5 * (P @ B + B.T @ P)).max())",
    ]
)

tune = nb(
    [
        "md:# 03 — Tuning at 64 agents, evaluated at 4096\n\nThe guarded gradient tuner of `tuning/` on the 8x8 "
        "mesh (30 steps here to keep the notebook short; the CLI default is 60), then the tuned gains on a 64x64 "
        "mesh without retuning.",
        HEADER + "\nfrom tuning import TuneConfig, tune\nfrom tuning.montecarlo import rollouts, summarize",
        "res = tune(TuneConfig(mesh=(8, 8), steps=30))\nprint('validation loss', res.loss_initial, '->', "
        "res.loss_final, f'({100 * (1 - res.loss_final / res.loss_initial):.1f} % lower)')\n"
        "print('margin', res.feasibility.margin, 'abscissa', res.feasibility.abscissa)\n"
        "print(np.round(np.asarray(res.gains.K), 3))",
        "h = res.history\nfig, ax = plt.subplots(1, 2, figsize=(11, 3.5))\n"
        "ax[0].plot([r['step'] for r in h], [r['loss'] for r in h]); ax[0].set_xlabel('step'); "
        "ax[0].set_ylabel('training loss')\n"
        "ax[1].semilogy([r['step'] for r in h], [r['margin'] for r in h]); ax[1].set_xlabel('step'); "
        "ax[1].set_ylabel('contractivity margin')",
        "sc = res.scenario\nx0 = tuple(a[0] for a in sc.initial_states(123, 1))\n"
        "for gains, name in ((sc.gains, 'paper'), (res.gains, 'tuned')):\n"
        "    tr = fj.simulate(sc.network, x0, gains, num_saves=401)\n"
        "    plt.semilogy(np.asarray(tr.t), np.linalg.norm(np.asarray(tr.q_err[:, 1]), axis=-1), label=name)\n"
        "plt.xlabel('t [h]'); plt.ylabel('|q error| of follower 1 [km]'); plt.legend(); plt.grid(alpha=.3)",
        "md:## The same gains at N = 4096 (64x64)",
        "big = fj.paper_sff((64, 64))\nq0, p0 = big.initial_states(7, 4)\nfor gains, name in ((big.gains, 'paper'), "
        "(res.gains, 'tuned at 64')):\n    s = summarize(rollouts(big.network, gains, q0, p0, big.t_final))\n"
        "    print(f\"{name:12s} loss {s['loss_mean']:.5f} +- {s['loss_sem']:.5f}, c_N max {s['c_n_max']:.3f}\")",
    ]
)

mc = nb(
    [
        "md:# 04 — A batched dispersion study\n\n512 seeded initial states of MODEL.md on the 8x8 mesh, "
        "vmapped (and sharded when there are several devices).",
        HEADER + "\nfrom tuning.montecarlo import rollouts, summarize",
        "sc = fj.paper_sff((8, 8))\nq0, p0 = sc.initial_states(0, 512)\n"
        "res = rollouts(sc.network, sc.gains, q0, p0, sc.t_final)\nsummarize(res)",
        "fig, ax = plt.subplots(1, 3, figsize=(14, 3.5))\nfor a, k in zip(ax, ('loss', 'c_n', 'final_error')):\n"
        "    a.hist(res[k], bins=40); a.set_xlabel(k); a.grid(alpha=.3)",
        "md:## The worst cases, replayed",
        "worst = np.argsort(res['c_n'])[-3:]\nfor i in worst:\n"
        "    tr = fj.simulate(sc.network, (q0[i], p0[i]), sc.gains, num_saves=401, save_controls=False)\n"
        "    e = np.linalg.norm(np.asarray(tr.q_err), axis=-1).max(axis=1)\n"
        "    plt.semilogy(np.asarray(tr.t), e, label=f'sample {i}: c_N = {fj.amplification(tr):.3f}')\n"
        "plt.xlabel('t [h]'); plt.ylabel('max_i |q error| [km]'); plt.legend(); plt.grid(alpha=.3)",
    ]
)

for name, book in (("01_paper_example", paper), ("02_scalability", scal), ("03_tuning", tune), ("04_monte_carlo", mc)):
    nbf.write(book, f"{name}.ipynb")
