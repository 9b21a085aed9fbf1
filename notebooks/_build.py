"""Regenerate the notebooks' sources: ``python notebooks/_build.py`` (then ``ruff check --fix notebooks``,
``ruff format notebooks``, and execute them, e.g. with nbclient; they are stored with their outputs)."""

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
        "md:## Trajectories of the six spacecraft: a 3-D view and the three projections",
        "from formation_jax.plotting import plot_paths, plot_top_view\nfig = plt.figure(figsize=(17, 4.5))\n"
        "plot_paths(fig.add_subplot(1, 4, 1, projection='3d'), traj)\n"
        "for k, (axes, name) in enumerate((((0, 1), 'top view (x-y)'), ((0, 2), 'x-z'), ((1, 2), 'y-z'))):\n"
        "    ax = fig.add_subplot(1, 4, k + 2)\n    plot_top_view(ax, traj, axes=axes)\n    ax.set_title(name)\n"
        "fig.subplots_adjust(left=0.02, right=0.98, wspace=0.35)",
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
        "md:# 02 — Scalability, real communication, and the PDE view\n\nc_N (docs/model.md) against N on chains and "
        "2-D meshes for each communication mode, the z-t heat map, one link's frequency response, and the "
        "paper's PDE model checked against the network. Sizes are small so the notebook runs in CI; "
        "`python -m formation_jax.scalability --out DIR` runs the same sweep up to 10^4 agents.",
        HEADER + "\nfrom formation_jax import scalability, pde\nfrom formation_jax.plotting import plot_heatmap",
        "md:## The SAS sweep\n\nEvery run uses the same fixed-step RK4 simulator (ideal communication keeps its "
        "exact acceleration loop), one orbit, docs/model.md's seeded initial states. Modes: ideal; every received "
        "value 0.05 h old; zero-order hold of 0.02 h; no acceleration sent, the receiver filters "
        "s/(0.05 s + 1) of the received momentum.",
        "comms = [scalability.mode_comm(m) for m in scalability.DEFAULT_MODES]\n"
        "rows = scalability.sweep(('chain', 'mesh'), (16, 64, 256), comms)\n"
        "for r in rows:\n    print(f\"{r['graph']:5s} N={r['N']:4d} {r['setting']:20s} c_N = {r['c_N']:.4g}\")",
        "fig, ax = plt.subplots(1, 2, figsize=(12, 4))\nfor a, graph in zip(ax, ('chain', 'mesh')):\n"
        "    for c in comms:\n        sel = [r for r in rows if r['graph'] == graph and r['setting'] == c.describe()]\n"
        "        a.loglog([r['N'] for r in sel], [r['c_N'] for r in sel], 'o-', label=c.describe())\n"
        "    a.set_title(graph + 's'); a.set_xlabel('N'); a.set_ylabel('c_N'); a.grid(alpha=.3, which='both'); "
        "a.legend(fontsize=8)",
        "md:## Why: one link's frequency response\n\nWith exact cancellation a follower's trajectory is its "
        "neighbour's passed through a link transfer T(s). Ideal: T = 1 (errors pass with gain exactly 1). "
        "Delayed: T = exp(-sH), |T| = 1 at every frequency, so disturbances do not grow, but the formation lags the "
        "leader by i H at depth i, a tracking error that grows with depth until it saturates at the size of the "
        "orbit. Estimated: T(s) = (s^2 I - F s + K)^-1 (s^2/(tau s + 1) I - F s + K) = I - tau s^3 (...)^-1, so "
        "per axis (Jbar's coupling aside) |T(j w)|^2 = 1 + 2 (tau / K) (Rb / K + tau) w^4 + O(w^6) > 1 at low "
        "frequencies for *every* choice of gains: chains are "
        "string unstable and c_N grows geometrically with depth.",
        "g = fj.paper_gains(); K = np.asarray(g.K); F = np.asarray(g.Jbar - g.Rbar); tau = 0.05\n"
        "w = np.logspace(-1, 3, 400)\n"
        "def link(s):\n    return np.linalg.solve(s * s * np.eye(3) - F * s + K, s * s / (tau * s + 1) * np.eye(3) "
        "- F * s + K)\n"
        "gain = [np.linalg.svd(link(1j * x), compute_uv=False)[0] for x in w]\n"
        "plt.semilogx(w, gain, label='estimated, tau = 0.05 h'); plt.axhline(1, color='k', lw=.8, label='ideal, delayed')\n"
        "plt.xlabel('w [rad/h]'); plt.ylabel('max singular value of T(jw)'); plt.legend(); plt.grid(alpha=.3)\n"
        "print('peak gain', max(gain), 'at w =', w[int(np.argmax(gain))], 'rad/h')",
        "md:## A predictor for delayed links: what it buys and what it costs\n\nA delayed link has gain 1 but lags H per link. A receiver that knows H can extrapolate what it receives: to first order q + H v and v + H a, to second order also H^2/2 a in q (`fj.link_response(..., predictor=k)`). The lag at low frequency goes, and the peak gain grows: the predicted velocity feeds the damping term, so at high frequency the link gains |I + Rbar H|. No causal predictor can do better. Write the link as T(s) = exp(-sH) P(s), where P (predictor and follower) is causal and stable, so analytic and bounded in the right half plane, and P(0) = 1. If |T(jw)| = |P(jw)| <= 1 at every w, then |P| <= 1 in the whole half plane, and by the Julia-Carathéodory lemma P'(0) = -b with b >= 0 real: P adds a lag b >= 0, and the link lags at least H. Removing any of the lag needs a gain above 1 at some frequency, and that gain compounds down the mesh.",
        'from formation_jax import Comm\n\nlate = Comm("delayed", delay=0.05)\nw = np.logspace(-1, 4, 500)\nfor k, name in ((0, "as received"), (1, "first-order predictor"), (2, "second-order predictor")):\n    r = fj.link_response(g, late, w=w, predictor=k)\n    plt.semilogx(w, r.gain, label=f"{name}: lag {r.lag:.3g} h, peak gain {r.peak_gain:.3g}")\n    print(f"{name:24s} lag per link {r.lag:.4f} h, peak gain {r.peak_gain:.4f} at {r.peak_frequency:.3g} rad/h")\nplt.axhline(1, color="k", lw=0.8)\nplt.xlabel("w [rad/h]")\nplt.ylabel("max singular value of T(jw)")\nplt.title("delayed link, H = 0.05 h")\nplt.legend(fontsize=8)\nplt.grid(alpha=0.3)',
        "md:## The field qt(z, t) along a chain of 128 agents (z = i / (N - 1), [definition3])\n\nIdeal: every agent "
        "decays on its own, nothing travels. Delayed: the lag builds up down the chain. Estimated: a wave grows "
        "as it travels.",
        "sc = fj.paper_sff((128,))\nx0 = sc.initial_state(2)\nfig, ax = plt.subplots(1, 3, figsize=(15, 3.8))\n"
        "for a, c in zip(ax, comms[:1] + comms[1:2] + comms[3:]):\n"
        "    tr = fj.simulate(sc.network, x0, sc.gains, t_final=6.0, num_saves=241, comm=c)\n"
        "    im = plot_heatmap(a, tr, log=True); a.set_title(c.describe()); fig.colorbar(im, ax=a, "
        "label='log10 |qt| [km]')",
        "md:## Drops and saturation\n\nPackets lost with probability 0.3 (the receiver holds the last value), "
        "and actuators limited to 20 km/h^2 per axis, on a 16x16 mesh.",
        "from formation_jax import Comm, Saturation\nsc = fj.paper_sff((16, 16))\nx0 = sc.initial_state(3)\n"
        "for name, kw in [('ideal', {}), ('ideal, 30 % drops', dict(comm=Comm(drop_prob=0.3))),\n"
        "                 ('sampled 0.02 h, 30 % drops', dict(comm=Comm('sampled', sample_period=0.02, drop_prob=0.3))),\n"
        "                 ('ideal, |u_k| <= 20', dict(saturation=Saturation(20.0)))]:\n"
        "    tr = fj.simulate(sc.network, x0, sc.gains, num_saves=201, **kw)\n"
        "    print(f'{name:28s} c_N = {fj.amplification(tr):.4f}, max |u| = {np.abs(np.asarray(tr.u)).max():.1f}')",
        "md:## The PDE view\n\nThe separable time factor T(t) of [eq:second-order], the matrix B of "
        "[eq:lyapanovEq], its eigenvalues and the paper's Lyapunov check (V = y1'K y1/2 + y2'M0 y2/2, "
        "dV/dt = -y2'Rb y2).",
        "B = pde.pde_matrix(g)\nchk = pde.lyapunov_check(g)\nprint('eig B:', np.round(chk.eigenvalues, 4))\n"
        "print('abscissa', chk.abscissa, '| max eig sym(Jb - Rb) =', chk.vdot_max, '| LaSalle:', chk.lasalle, "
        "'| stable:', chk.stable)\n"
        "t = np.linspace(0, 8, 200)\nT = pde.time_factor(g, [1.0, 0.5, -0.5], [0, 0, 0], t)\n"
        "plt.plot(t, T, label=['T_x', 'T_y', 'T_z']); plt.xlabel('t [h]'); plt.ylabel('T(t)'); plt.legend(); "
        "plt.grid(alpha=.3)",
        "md:### The network against its continuum model as r grows\n\nA smooth initial profile g(z) on chains of r "
        "agents, compared with the continuum solution qt(z, t) = Phi(t) g(z) of the PDE, and the backward "
        "difference of [finitediffrence] against d qt / dz; independent draws (docs/model.md) for contrast.",
        "study = pde.continuum_study(sizes=(8, 32, 128, 512))\n"
        "print(f\"{'r':>4s} {'delta':>8s} {'match':>9s} {'residual':>9s} {'dz err (z_i)':>13s} {'dz err (mid)':>13s} "
        "{'|dz| random':>12s}\")\n"
        "for r in study:\n    print(f\"{r['r']:4d} {r['delta']:8.4f} {r['match']:9.1e} {r['residual']:9.1e} "
        "{r['grad_error_pointwise']:13.2e} {r['grad_error']:13.2e} {r['grad_random']:12.1f}\")",
        "md:The same on r x r meshes with the separable profile X(z^1) X(z^2) v of [eq:seperation-Var]: "
        "the network's errors are X X T(t) at every agent (differences along z^1).",
        "for r in pde.continuum_study(sizes=(4, 8, 16, 32), dims=2):\n"
        "    print(f\"{r['r']:3d} x {r['r']:<3d} N = {r['N']:5d}  match {r['match']:.1e}  residual {r['residual']:.1e}  \"\n"
        "          f\"dz1 err (z_i) {r['grad_error_pointwise']:.2e}  |dz1| random {r['grad_random']:.1f}\")",
        "md:What this shows, and where the paper's PDE statement does not hold:\n\n"
        "* The network does not approximate the PDE better as r grows: it satisfies the PDE's operator "
        "(qt_tt + F2 qt_t + F1 qt = 0) *exactly* at every agent for every r (residual ~1e-12), so its errors are "
        "the continuum solution sampled at the grid points to solver tolerance on every mesh, coarse or fine.\n"
        "* Refinement only makes the backward difference converge to the derivative: first order at z_i as "
        "[finitediffrence] reads, second order at midpoints, and only for smooth initial data.\n"
        "* For independent initial draws there is no continuum field: differences grow like r, and the separable "
        "form X(z) T(t) does not hold. The uniform bound holds agent by agent, |x_i(t)| <= sup_t ||expm(A t)|| "
        "|x_i(0)|.\n"
        "* [eq:BC]'s qt(0, t) = 0 needs the leader on its reference, and no agent enforces the Neumann condition.\n"
        "* Off the ideal network the operator residual is O(1): the PDE model no longer describes the network.",
        "sc = fj.paper_sff((8,))\nx0 = sc.initial_state(0)\nfor c in comms:\n"
        "    tr = fj.simulate(sc.network, x0, sc.gains, t_final=2.0, num_saves=41, comm=c)\n"
        "    print(f'{c.describe():20s} max |operator residual| = "
        "{np.abs(pde.operator_residual(sc.network, sc.gains, tr)).max():.2e}')",
    ]
)

tune = nb(
    [
        "md:# 03 — Tuning at 64 agents, evaluated at 4096\n\nThe guarded gradient tuner of `tuning/` on the 8x8 "
        "mesh (30 steps here to keep the notebook short; the CLI runs until the loss has converged, 93 steps at 64 agents, at most 200), then the tuned gains on a 64x64 "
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
        "md:## Robust tuning: the loss measured with estimated accelerations\n\nNo acceleration is sent; "
        "followers filter the received momentum (tau = 0.05 h). The tuner minimises the same loss in that setting "
        "(fixed-step simulator, same guards); the tuned gains are then compared with the paper's under the same "
        "setting: the worst c_N over the 4x4 validation states, and c_N on a chain of 128 agents, where the "
        "estimated link's gain above 1 compounds. No gains can make that gain <= 1 (notebook 02), so at best tuning "
        "lowers the growth; it cannot remove it.",
        "from formation_jax import scalability\n\n"
        "rob = tune(TuneConfig(mesh=(4, 4), steps=20, comm='estimated', filter_tau=0.05, val_every=5))\n"
        "print('validation loss', rob.loss_initial, '->', rob.loss_final, '| c_N', rob.c_n_start, '->', "
        "rob.c_n_final)\n"
        "est = [scalability.mode_comm('estimated')]\nfor gains, name in ((fj.paper_gains(), 'paper'), (rob.gains, "
        "'robust')):\n    r = scalability.sweep(('chain',), (128,), est, gains=gains)[0]\n"
        "    print(f\"{name:7s} chain of 128, estimated: c_N = {r['c_N']:.4g}\")",
        "md:## Where the network matters: per-agent gains and gain fields\n\n"
        "`python -m tuning.gain_study` tunes shared gains, per-agent gains and a gain field of degree 1 "
        "(`--gains-kind`) at 64 agents, each until converged or 200 steps, with delayed links (H = 0.05 h) and with "
        "estimated accelerations (tau = 0.05 h), and evaluates them without retuning on fresh initial states at 64 "
        "and at 4096 agents (a field at the big mesh's coordinates, per-agent gains from the nearest small agent). "
        "It takes about 22 minutes, so this notebook reads the table it wrote (docs/gain_study.csv). "
        "`lag loss` is the loss of a run that starts exactly on the reference: what the link alone costs.",
        "import csv\nimport os\n\n"
        "with open(os.path.join(os.path.dirname(fj.__file__), '..', 'docs', 'gain_study.csv')) as fh:\n"
        "    study = list(csv.DictReader(fh))\n"
        "print(f\"{'setting':9s} {'gains':9s} {'steps':>5s} {'val 64':>8s} {'loss 64':>8s} {'loss 4096':>10s} \"\n"
        "      f\"{'c_N 4096':>10s} {'lag loss 4096':>13s}\")\n"
        "for r in study:\n"
        "    print(f\"{r['setting']:9s} {r['gains']:9s} {r['steps']:>5s} {float(r['val_loss_64']):8.4g} \"\n"
        "          f\"{float(r['loss_64']):8.4g} {float(r['loss_4096']):10.4g} {float(r['c_N_4096']):10.4g} \"\n"
        "          f\"{float(r['lag_loss_4096']):13.4g}\")",
        "md:What the table says (the run of 2026-12-17):\n\n* **Shared gains are the best of the three at 4096 agents in both settings.** Delayed: loss 31.6 against 41.9 for the paper's gains, 35.5 for the field and 41.9 for per-agent gains; estimated: c_N 9.6e5 against 5.4e7 (paper), 1.0e6 (field) and 1.1e7 (per-agent).\n* **Per-agent gains overfit.** With 64 x 12 parameters and 4 training draws the training loss falls (delayed 1.09 -> 0.77) while the validation loss rises from step 10 (1.066 -> 1.20); the tuner keeps the best validated iterate, which for delayed links is the start (the paper's gains), and for estimated accelerations a step-40 iterate that is worse than shared gains at 64 agents already (0.0764 against 0.0494).\n* **A field of degree 1 sits between:** better than the paper's gains everywhere, worse than shared gains.\n* **Delayed links: the loss is mostly the lag.** A run that starts on the reference costs 0.926 with the paper's gains and 0.755 with the tuned shared gains, 87 % and 89 % of their losses at 64 agents (99 % at 4096). The lagged reference itself (every agent at q_r(t - d H) at depth d, whatever the gains; `tuning.gain_study.lag_loss`) costs 1.014 at 64 agents and 43.57 at 4096. That is more than the tuned one-orbit losses, because within one orbit the followers have not settled onto it: it is what a settled formation costs, not a lower bound.\n* **Estimated accelerations at 4096 agents diverge for every gain kind** (the link's gain above 1 compounds over ~126 links); tuning lowers the growth 56-fold, it cannot remove it.\n* The tuner's reported validation loss agrees with the fresh-state evaluation at 64 agents to 0.2-3.4 %.",
    ]
)

mc = nb(
    [
        "md:# 04 — A batched dispersion study\n\n512 seeded initial states of docs/model.md on the 8x8 mesh, "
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
