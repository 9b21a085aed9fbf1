"""A design report before any simulation: ``python -m formation_jax.design``.

From the gains, the setting and the graph alone it predicts what a simulation would show:

* the paper's checks: the spectral abscissa of F_d and the contractivity margin of N(eps);
* the link (`formation_jax.link_response`): its peak gain and where it occurs, whether a chain is
  string stable (peak <= 1), the lag per link, the depth of the graph (longest leader-to-agent
  path) and the growth it predicts at that depth, peak_gain ** depth;
* the actuator: the feedforward each agent needs to hold its place in the formation over one orbit
  (u_i^ff, the control on the exact reference), which agents need more than ``--umax``, and a bound
  on the extra demand of the initial perturbation.

The transient bound is exact for the CW linearisation with ideal links and identical gains, where
every agent's tracking error obeys x_i(t) = expm(A t) x_i(0) on its own (docs/model.md, the
oracle): |u_i - u_i^ff| <= sup_t ||C expm(A t)||_2 max |x_i(0)|, with C = [Hess U - K, F + G] the
linearised control deviation (the Hessian of U at the origin: CW's for the nonlinear model) and
max |x_i(0)| that of the seeded perturbation, sqrt(n (1 + 0.25)).
In other settings it is the ideal-link value.

``python -m formation_jax.simulate`` runs the same checks and warns, one line each, when one fails.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

import formation_jax as fj
from formation_jax import cli as _cli
from formation_jax.scenarios import P_SPREAD, Q_SPREAD
from formation_jax.simulate import add_scenario_args, parse_one_line, scenario_from_args

__all__ = ["design_report", "warnings_of", "run", "main"]


def _depth(graph) -> int:
    """Longest leader-to-agent path: sum_k (r_k - 1) on a mesh."""
    return int(sum(r - 1 for r in graph.shape))


def _feedforward_peaks(net, t_final, num_times=721):
    """max over a grid of one horizon of |u_i^ff| per axis and of |u_i^ff| in norm: (N, n), (N,).

    Computed in blocks of times (about 2e6 numbers each), so the grid never sits in memory whole."""
    import jax

    ts = np.linspace(0.0, float(t_final), int(num_times))
    block = max(1, min(ts.size, 2_000_000 // (net.num_agents * net.n)))

    @jax.jit
    def peaks(t):
        ff = jax.vmap(net.feedforward)(t)
        return jax.numpy.abs(ff).max(axis=0), jax.numpy.sqrt(jax.numpy.sum(ff**2, axis=-1)).max(axis=0)

    axis = np.zeros((net.num_agents, net.n))
    norm = np.zeros(net.num_agents)
    for s in range(0, ts.size, block):
        chunk = ts[s : s + block]
        chunk = np.concatenate([chunk, np.repeat(chunk[-1:], block - chunk.size)])  # one shape: one compile
        a, b = peaks(jax.device_put(chunk))
        axis, norm = np.maximum(axis, np.asarray(a)), np.maximum(norm, np.asarray(b))
    return axis, norm


def _transient_bound(gains, agents) -> float | None:
    """sup_t ||C expm(A t)||_2 max |x(0)| (module doc), with the Hessian of the agents' potential at
    the formation's origin (the CW one for the nonlinear model); None for per-agent masses."""
    import scipy.linalg

    if agents.M.ndim != 2 or agents.G.ndim != 2 or agents.potential_params is not None:
        return None
    n = gains.n
    A = fj.closed_loop_matrix(gains, agents.M)  # [[0, M0^-1], [-K, F M0^-1]]
    C = fj.control_deviation_matrix(gains, agents)
    ts = np.linspace(0.0, 20.0 / max(1e-9, -float(np.linalg.eigvals(A).real.max())), 2001)
    step = scipy.linalg.expm(A * (ts[1] - ts[0]))
    E, worst = np.eye(2 * n), 0.0
    for _ in ts:
        worst = max(worst, float(np.linalg.norm(C @ E, 2)))
        E = step @ E
    return worst * np.sqrt(n * (Q_SPREAD**2 + P_SPREAD**2))


def design_report(
    sc: fj.Scenario,
    gains: fj.Gains,
    comm=None,
    saturation=None,
    t_final=None,
    actuator: bool = True,
    *,
    checks: tuple | None = None,
) -> dict:
    """The report of the module doc as a dict (the keys of ``--json``); ``actuator=False`` leaves
    out the actuator section (which evaluates the feedforward of every agent over the horizon).
    ``checks`` = ``(fj.spectral_abscissa(gains), fj.contractivity_margin(gains)[0])`` when the
    caller has them already (per-agent gains at N = 16384: 0.6 s)."""
    comm = fj.Comm() if comm is None else comm
    absc, margin = (fj.spectral_abscissa(gains), fj.contractivity_margin(gains)[0]) if checks is None else checks
    report = {"hurwitz_abscissa": absc, "contractivity_margin": margin}
    depth = _depth(sc.graph)
    if gains.per_agent or comm.lossy:
        why = "per-agent gains" if gains.per_agent else "packet drops (a lossy link is not time-invariant)"
        report["link"] = {"note": f"no single link response with {why}", "depth": depth}
    else:
        r = fj.link_response(gains, comm)
        report["link"] = {
            "peak_gain": r.peak_gain,
            "peak_frequency": r.peak_frequency,
            "string_stable": r.string_stable,
            "lag_per_link": r.lag,
            "depth": depth,
            "predicted_growth": r.peak_gain**depth,
        }
    if not actuator:
        return report
    T = sc.t_final if t_final is None else float(t_final)
    per_axis, in_norm = _feedforward_peaks(sc.network, T)
    kind = "axis" if saturation is None else saturation.kind
    if kind == "axis":
        max_ff = per_axis.max(axis=0).tolist()  # per axis
        need = per_axis.max(axis=1)
    else:
        need = in_norm
        max_ff = float(need.max())
    umax = None if saturation is None else saturation.umax
    bad = [] if umax is None else np.flatnonzero(need > umax).tolist()
    report["actuator"] = {
        "umax": umax,
        "saturation": kind,
        "feasible": not bad,
        "max_feedforward": max_ff,
        "infeasible_agents": bad,
        "transient_bound": None if gains.per_agent else _transient_bound(gains, sc.network.model),
    }
    return report


def warnings_of(report: dict) -> list[str]:
    """One line per failed check of a report (what ``formation_jax.simulate`` warns)."""
    out = []
    link = report["link"]
    if "peak_gain" in link:
        if not link["string_stable"]:
            out.append(
                f"one link amplifies: peak gain {link['peak_gain']:.4g} at {link['peak_frequency']:.3g} rad/h, "
                f"so errors can grow about {link['predicted_growth']:.3g}x at depth {link['depth']} (not string stable)"
            )
        if link["lag_per_link"] > 0 and link["depth"] > 0:
            out.append(
                f"each link lags {link['lag_per_link']:.3g} h: the deepest agent (depth {link['depth']}) follows the "
                f"leader {link['lag_per_link'] * link['depth']:.3g} h late, a tracking error no gain removes"
            )
    act = report.get("actuator", {"feasible": True})
    if not act["feasible"]:
        bad = act["infeasible_agents"]
        shown = ", ".join(map(str, bad[:8])) + (", ..." if len(bad) > 8 else "")
        out.append(
            f"{len(bad)} agent(s) need more than --umax {act['umax']:g} km/h^2 just to hold their place "
            f"(agents {shown}): the formation cannot be held"
        )
    return out


def build_parser():
    ap = argparse.ArgumentParser(
        prog="python -m formation_jax.design",
        description="Predict link gain, lag and actuator demand of a formation before simulating it.",
    )
    add_scenario_args(ap)  # --t-final: the horizon of the feedforward
    ap.add_argument("--json", default=None, metavar="FILE", help="also write the report as JSON")
    _cli.add_setting_args(ap)
    return ap


def run(argv=None) -> int:
    args = parse_one_line(build_parser(), argv)  # bad flags: one line, as formation_jax.simulate
    if args is None:
        return 2
    try:
        fj.graphs.parse_mesh(args.mesh)  # the mesh's error first, as in formation_jax.simulate
        comm, saturation, _ = _cli.setting_from_args(args)
        sc, gains = scenario_from_args(args)
        report = design_report(sc, gains, comm, saturation, args.t_final)
        if args.json:

            def write(path):
                with open(path, "w") as fh:
                    json.dump(report, fh, indent=2)

            _cli.atomic_write(args.json, write)
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    link, act = report["link"], report["actuator"]
    print(
        f"mesh {args.mesh} (N={sc.graph.num_agents}), {comm.describe()}: "
        f"abscissa(F_d) {report['hurwitz_abscissa']:.4g}, contractivity margin {report['contractivity_margin']:.4g}"
    )
    if "peak_gain" in link:
        print(
            f"link: peak gain {link['peak_gain']:.4g} at {link['peak_frequency']:.3g} rad/h "
            f"({'string stable' if link['string_stable'] else 'NOT string stable'}), lag {link['lag_per_link']:.3g} h "
            f"per link, depth {link['depth']}, predicted growth {link['predicted_growth']:.3g}"
        )
    else:
        print(f"link: {link['note']}")
    ff = act["max_feedforward"]
    ff_text = ", ".join(f"{v:.3g}" for v in ff) if isinstance(ff, list) else f"{ff:.3g}"
    bound = "n/a" if act["transient_bound"] is None else f"{act['transient_bound']:.3g}"
    status = "feasible" if act["feasible"] else f"{len(act['infeasible_agents'])} agents infeasible"
    print(
        f"actuator: largest feedforward {ff_text} km/h^2 ({act['saturation']}), transient bound {bound} km/h^2,", status
    )
    for line in warnings_of(report):
        print(f"warning: {line}")
    return 0


def main():
    _cli.enable_compilation_cache()
    sys.exit(run())


if __name__ == "__main__":
    main()
