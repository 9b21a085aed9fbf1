"""Side-by-side benchmarks: ``python -m benchmarks.run [--quick] [--only fixed]``.

formation_jax against the NumPy/SciPy peer of `benchmarks.peer`, measured
in the same run on the same machine: the paper's network on square meshes, one
orbit, rtol = atol = 1e-6.  Each measurement runs in its own subprocess, so
compile time, run time and peak memory (max RSS) are those of that job alone.
Writes ``benchmarks/RESULTS.md`` (or ``--out``).  Timings are never asserted
in tests; ``--quick`` is a small subset that finishes in about two minutes.  The off-ideal
section (every non-ideal setting of the fixed-step simulator against
`benchmarks.peer.PeerFixedStep` at 128x128, about 20 minutes) is part of a full run, and
``--only fixed`` reruns it alone and replaces it in the file.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TOL = 1e-6
CACHE_ENV = "FORMATION_JAX_CACHE_DIR"  # formation_jax.cli.CACHE_ENV (the driver does not import jax)

LEVERS = """
## What was tried, and what it gave

Measured with short timing scripts during development on this machine (not re-run by this command).
The same job's time varies by up to 2x between processes here, so every comparison below was made
inside one process, alternating the variants.

### The progress bar of a compiled run (2026-12-16)

- A host callback (`jax.debug.callback`) at every save point costs 0.3-0.5 ms each, the computation
  waiting for it: +12 % on the whole `fj.simulate` call of the ideal 128x128 run with 1001 saves
  (2.57 -> 2.87 s), +2.6 % on the delayed one with 201 saves (4.00 -> 4.11 s).
- Reporting at about 50 evenly spaced saves only (`lax.cond` around the callback): +1.4 %, +0.1 % and
  -1.2 % (noise) in the table above. Kept.
- Ctrl-C needs no callback at all: a watcher thread reads the signal from `signal.set_wakeup_fd`'s pipe,
  which CPython's C-level handler writes while the main thread waits inside XLA, and ends the process
  (measured: exit 130 0.026-0.039 s after the signal, three times, in the middle of a 64x64 delayed run;
  a script starts `simulate --progress`, waits for the bar, sends SIGINT and times `wait()`).

### The contractivity check of per-agent gains (2026-12-16)

- Before: every agent's N(eps) at each of the 113 grid points and about 15 golden-section points,
  32 s at N = 16384 (`--gain-spread 0.2`): per eps 0.22 s of batched `np.linalg.eigvals` on
  (16384, 12, 12) and 0.08 s building the matrices. `jnp.linalg.eigvals` (LAPACK too): 0.36 s per eps.
- The best eps is not always the smallest: on 6000 random gain sets near the paper's (1069 with a
  margin), some peak inside the grid, up to 42 % above the margin at eps = 1e-12. So the search over
  eps stays; only the agents it looks at change.
- N(eps) is Hamiltonian, and its characteristic polynomial is
  det(s^2 I + s (F^T - F) + (eta (eta + eps) - 1) F F^T), a gyroscopic quadratic: for
  eps >= 1/eta - eta every eigenvalue is imaginary (margin 0). True, but a smaller eigenproblem does
  not follow from it; not used.
- Kept: the search on the 32 agents lowest at the first grid point, checked against every agent at the
  eps it finds (more candidates when one is lower there), identical gain sets once. 0.57-0.60 s at
  N = 16384, the same margin and eps to the last digit (the section above); tests compare it with the
  search over every agent on five gain sets, and with one candidate (several rounds).

### The test suite's time (2026-12-16)

- 423 s -> 376-378 s on this machine (2 workers): one compilation cache shared by every process of a
  session (pytest workers, notebook kernels, command subprocesses; it starts empty each session),
  eager `fj.solve`/`FixedStep` calls that no longer recompile, jitted gradients in tests, a vectorised
  NumPy reference model, `operator_residual` as one program, fewer command subprocesses.
- Tried and dropped: the notebooks first in the queue (389 s, no better); XLA backend optimisation
  level 0 for the notebooks (the sweep cell 25.6 -> 36.3 s: slower programs cost more than the
  compiles save).
- 2026-12-17: measured where the suite's CPU time goes (a pytest plugin listening to
  `jax.monitoring`'s compile events in every worker): of 742 CPU seconds, XLA backend compiles take
  300 s in the workers alone (1639 programs, 1229 of them missed by the session cache), tracing and
  lowering 95 s; the notebooks' kernels and the command subprocesses compile on top of that. The
  largest programs are the adaptive solve (`_run`, 79 s), the gradients (63 s), the fixed-step
  rollout (50 s) and diffrax's own solve (24 s).
- 2026-12-17: XLA CPU's elemental emitters instead of its fusion emitters in the test session
  (`--xla_cpu_use_fusion_emitters=false`, tests/conftest.py): the backend compile of a delayed and an
  estimated 8x8 program 1.18 -> 0.82 s, of two adaptive ones 3.15 -> 2.03 s; the suite 380 -> 325 s
  in the repository, 331.9 s on a fresh clone (`.ci/run`, 339.9 s with the install). The two code
  generators round differently in the last bit (delayed, sampled, drop and saturated 8x8 runs and a
  loss gradient differ by 1 ulp here and there; adaptive ideal, estimated and per-agent runs are
  equal bit for bit); every test passes unchanged. Not for users: at 128x128 the programs it builds
  run at about the same speed off the ideal network (delayed 3.2 / 3.8 -> 3.0 / 3.4 s) but 20 %
  slower in the paper's setting (1.21 / 1.26 -> 1.45 / 1.46 s, two alternated runs each).
- Tried and dropped 2026-12-17: caching only programs that take 0.3 s or more to compile
  (`jax_persistent_cache_min_compile_time_secs`; 1229 cache writes -> 81): no faster, 376 -> 415 s
  in one run (the hits went from 356 to 9; the workers' compile time also rose, 300 -> 352 s, so
  part of that is the machine's noise).

* Closed-form loop solution (third session): with the controller's model equal to the plant and a
  shared mass and gains, `(I - W)^-1 b = -K (q - Z - r q_r) + F M0^-1 (p - r p_r) + r pdot_r` with two
  constants solved once (`Network._accelerations_reduced`, tested equal to the explicit solve). At
  128x128 one Tsit5 step went from 11.0 ms (explicit wavefront) to 4.1 ms with three 3 x 3 dots per
  evaluation and 3.4 ms with one (N, 6) x (6, 6) product. The explicit solve stays available
  (`reduce=False`) and is what the "explicit loop" table measures.
* Elementwise 3 x 3 products instead of dots: 0.05 against 0.095 ms per product alone at N = 16384,
  but 9.8 against 3.8 ms per Tsit5 step: XLA on CPU fuses a cheap elementwise vector field into every
  stage combination, error estimate and dense-output stack that reads it (recomputing it up to 7
  times), while a dot's output is materialised once. Dots kept.
* A gather-free 2-D wavefront (grid skewed by pad + reshape, rows updated in place by a `fori_loop`
  in a flat (C, L * P) buffer, transpose by `custom_linear_solve`): 0.21 against 0.69 ms per solve
  alone at 128x128, but slower inside a solve (15-24 against 11-12 ms per step): XLA fused the
  computation of b into the skew's pad / reshape / transpose (3 ms per evaluation;
  `optimization_barrier` is removed on CPU before fusion). Forming b in the skewed layout, or inside
  the loop body, removed that fusion but not the cost (the body then took ~5 us per wavefront). Not kept.
* FFT convolution with the binomial Green's function of the interior recurrence (an exact parallel
  2-D solve): 2.4 ms per solve at 128x128 (XLA CPU rfft2 of 3 x 256 x 256) against 0.7 ms for the
  wavefront. Not kept.
* XLA single-threaded (`--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1`): the same
  step time within the noise.
* A two-point save grid (`ts = [t0, t1]`, what the forward rows use) now saves with `SaveAt(t0, t1)`:
  no dense-output coefficients per step, 2.51 against 2.91 ms per step at 128x128.
* Error norm as `sqrt(vdot / n)` instead of diffrax's RMS norm: no gain (2.73 against 2.51 ms).
* Compiling without XLA's YNNPACK fusions (`compiler_options={"xla_cpu_experimental_ynn_fusion_type": ""}`):
  1.84 against 2.17 ms per step at 128x128 (the error norm's reduction and the small dots run as
  YNNPACK fusions). Measured later in one process on the other workloads, default against without:
  explicit loop 128x128 3.17 / 3.03 s, loss forward 32x32 0.199 / 0.165 s, value+grad 0.604 / 0.576 s,
  256-sample batch loss at 8x8 2.71 / 2.67 s; nothing slower. Not adopted yet: an experimental XLA
  option that every jitted entry point would need to pass, guarded for jax versions without it.

* Per-step profile at N = 16384 with diffrax's `Tsit5`: about 15 ms per step, of which the 6 vector-field
  evaluations were about 6 ms. diffrax runs RK stages in an inner loop that writes each stage into a
  (stages, *y) buffer; on CPU those buffer updates were the rest. `FusedTsit5` (same tableau, stages
  unrolled so each stage is one fused expression) took it to 9.3 ms per step with identical steps and
  results (1e-12, tested). `scan_kind="lax"` / `"bounded"` on diffrax's Tsit5 gave no gain.
* Neighbour means on a mesh as D zero-padded grid shifts instead of gather + segment sum: the 128x128
  vector field went from about 2.2 ms to 1.0 ms together with the next item.
* With the controller's model equal to the plant, `b = -K (q - q*) + (Jb - Rb) M0^-1 (p - p*)` is formed
  without evaluating the cancelling grad U and G p terms (tested equal to the general path).
* The exact acceleration loop on a 2-D mesh (wavefront forward substitution, `sum r^k - 1` sequential
  steps) costs about 0.75 ms per evaluation at 128x128 and 25 ms at 512x512: the per-step cost of a
  sequential `lax.scan` on CPU, dominated by writing each wavefront row. Tried without gain: `unroll`
  4 and 16 (slower), a (3, P) layout (same), a fully unrolled program (did not finish compiling in 10
  minutes). Not tried yet: an FFT-based exact solve in the frequency domain along one axis, a blocked
  multi-level wavefront.
* (N, 3) versus (3, N) layouts of the elementwise work: no measurable difference (the potential's
  gradient is transcendental-bound, about 0.25 ms for 16384 agents).
* `lax.scan(unroll=2)` on the wavefront: 0.46-0.57 ms against 0.55-0.66 ms per evaluation at 128x128
  over repeated runs, within the noise; 3 no better, 4, 8 and 16 slower (0.84, 0.94, 2.9 ms).
* float32 (`simulate(..., dtype=jnp.float32)`): at 128x128 and rtol = atol = 1e-4 (float32 cannot resolve
  1e-5 of positions ~1000 km from the leader) 182 steps at 17.7 ms against float64's 155 steps at 12.5 ms:
  slower here, since the step is overhead-bound, not bandwidth-bound; at 1e-5 float32 needed 1137 steps.
  It stays an option, never the default.
* Fixed-step RK4 for Monte Carlo (`python -m tuning.montecarlo --fixed-step`, also used by every non-ideal
  setting): loss within 7e-6 of the adaptive solve at dt = 0.005 h (fourth order, tested); 64 samples at 64
  agents, whole process 8.2 s against 10.9 s adaptive.

Start-up (fourth session; whole-process and first-step targets):
* Import: `ml_dtypes` 0.7.0's extension takes 0.8 s to register its NumPy ufunc loops (0.005-0.08 s for
  0.6.0, with NumPy 2.2 and 2.4 alike; `python -X importtime`, perf shows `PyUFunc_AddLoop`): pinned
  `< 0.7`. `scipy.linalg` (0.2 s) is imported only where `expm` is used, and the contractivity margin's
  refinement is a golden-section search instead of `scipy.optimize` (0.2-0.4 s to import). Importing
  formation_jax went from 2.2 s to 1.0-1.3 s.
* A 128x128 `formation_jax.simulate` run, by phase (jax monitoring events): trace 0.46 s, lowering
  0.13-0.30 s, XLA compile 1.6-2.0 s, solve 0.8 s, plus about 0.5 s of small compiles (reference, initial
  state, loop constants). JAX's persistent compilation cache, on for the command-line tools, replaces the
  compiles by 0.15 s of loading on later runs: 7.0 -> 4.2 s here.
* The vector field as its own jitted call (`_simulate._term`, `objective.cost_term`): later traces of the
  solve's step reuse its jaxpr and its batched / differentiated forms. Tracing the tuner's batched
  value_and_grad at 8x8: 15.7 -> 5.4 s; trace + compile of the gradient worker at 32x32: 25.3 -> 15.8 s.
  Same losses to the last bit, same run times (XLA inlines the call): forward 128x128 0.84 / 0.89 s
  against 0.93 / 0.82 s, value+grad 32x32 0.83 against 0.79 s.
* Gradient timing: the worker now alternates forward and value+grad calls and keeps the best of 3 of
  each. The first forward call ran up to 60 % slower than later ones, so the single-call ratios of the
  earlier runs (2.88x, 2.95x) understated the gradient's cost. Interleaved, best of 6 in one process at
  32x32: forward 0.152 s, value+grad 0.537 s (3.5x); of that, the forward half of `jax.vjp` (with the
  checkpoint writes) 0.207 s and the backward 0.393 s, which re-runs each step forward before
  transposing it (equinox's checkpointed while loop keeps states, not residuals). 310 to 1024
  checkpoints made no consistent difference (0.50-0.62 s, within the noise).
* The tuning loss's forward solve costs 4-5x the plain forward (32x32: 0.18 against 0.04 s; 128x128:
  3.0 against 0.8 s), measured by building its running cost up term by term in one process: the
  position error adds nothing measurable, u = pdot - drift(q, p) doubles the time, u_ff (the drift at
  the reference) adds as much again. The drift's grad U was autodiff of the per-agent potential (a
  reduction over the length-3 axis and a scatter per agent, which XLA on CPU does not vectorise);
  `HillPotential.gradient` computes it in closed form by columns: 0.126 against 0.317 ms at N = 16384
  alone, and the 128x128 loss forward 2.16 against 3.02 s. At 32x32 and below the loss is bound by
  the number of kernels per evaluation (28 fusions against 18 for the position term alone), so
  the tuner's 8x8 steps and the Monte Carlo batch (19.0 against 19.9 s) barely change.
* Of those kernels, four were (N, n) x (n, n) products of the broadcast leader state (M0 qdot_r,
  M0 pdot_r, and (G + R) M0^-1 of p_ref). With shared matrices `Network.reference` / `feedforward`
  now form the one n-vector and broadcast it: loss forward 32x32 0.116 -> 0.079 s, value+grad
  0.396 -> 0.355 s, 128x128 loss forward 2.2 -> 1.2 s, and the Monte Carlo run of 1024 samples at
  8x8 19.0 -> 9.7 s. The gradient / forward ratio grows (3.4x -> 4.5x at 32x32) because the forward
  lost more than the gradient did: the backward pass is untouched by the u_ff terms.

Seventh session (gradient at large N):
* The reverse pass evaluated `running_cost` on the rebuilt stage states, which runs the closed loop
  again: at every stage the products for pdot, M0^-1 p and (G + R) qdot on all agents ((N, 3) or
  (N, 6) dots), and in the backward their transposes. The profile at 128x128 (one step per block)
  showed about 15 such products per step, 0.3-0.8 ms each, beside the 2.9 ms fusion of the cost's
  elementwise backward.
* In closed form pdot is a row map too: `affine_basis_stages` also returns the stage rates on the
  basis rows, so every agent's `[q - Z, pdot, p]` at every stage is `Y @ C` with C (7, 9). With G and
  R shared, `u - grad U(q) = pdot + (G + R) M0^-1 p` is linear in the row as well and is folded into C:
  `[q - Z, u - grad U(q)] = Y @ C` with C (7, 6). Per agent only that product, grad U(q), the cost
  and their vjp remain. Per-agent G or R keep the (7, 9) form (tested against the checkpointed pass).
* value+grad / forward, one orbit, each set alternated in one process, best of 5:
  - 128x128: 3.20x (4.34 s against 1.36 s) before; `[q - Z, pdot, p]` 2.92x; folded 1.99x
    (2.88 s against 1.45 s);
  - 32x32: `[q - Z, pdot, p]` 2.32x, folded 1.68x (the last full run before had 2.67x);
  - 256x256 (the benchmark's worker, one timing): 14.1 s against 7.6 s, 1.86x (3.42x in the last full
    run before).
* Block size re-checked at 32x32, 2^16, 2^18 and 2^20 stage values per block: 1.98x, 1.85x, 1.94x,
  within the noise; 2^18 kept.
* The mass inverse M0^-1 (`Agents.with_mass_inverse`, once per solve) was `jnp.linalg.inv`, LAPACK's LU.
  A profile of the cold 128x128 simulate command showed 0.41 s in lowering that one LU: the first
  LAPACK call lowered in a process imports SciPy (jaxlib looks its LAPACK kernels up there, about 250
  modules). `formation_jax.agents.spd_inverse` writes the n x n SPD inverse out as elementwise
  Gauss-Jordan steps (n <= 8; tested against LAPACK with derivatives), and the simulate and Monte Carlo
  commands no longer import SciPy. Cold 128x128 simulate command, old and new alternated, 8 pairs:
  3.15-4.00 s against 2.87-3.56 s (new faster in 6 of 8 pairs, by 0.26 s on average). Monte Carlo
  command, one cold run each: 11.6 against 10.7 s.
* XLA's older CPU emitters (`--xla_cpu_use_fusion_emitters=false`) compile the 128x128 simulate
  program in 1.1-1.3 s against 1.65-1.76 s (three alternated runs), but the code runs slower: one
  orbit at 512x512 3.2 s against 2.7-2.9 s, the 8x8 loss at batch 8 0.23 s against 0.11 s. Not set:
  it trades run time for start-up in every command, and XLA aborts on flags it does not know, so a
  later jax could fail at start.

Sixth session (gradient target):
* Before: the loss's gradient went through diffrax's `RecursiveCheckpointAdjoint`, whose backward pass re-runs
  every step forward from its stored state before transposing it: 3.9-4.3x the forward at N = 1024.
* Closed-form reverse pass, `Objective(adjoint="closed-form")`, the default where the closed form applies:
  - After k accepted steps every agent's state is `[q0_i - Z_i, p0_i, r_i] @ A_k` for one 7 x 7 matrix A_k.
    Every stage value is `... @ A_k @ S_(k,i)`, with S the basis-row stages of `AffineTsit5`.
  - The forward solve (FusedTsit5, unchanged) also saves its accepted step times. That is `SaveAt(steps=True)`
    of a scalar: 0.96-1.0x the plain forward.
  - The reverse pass first composes the A of every block start (7 x 7 products). It then walks the blocks
    backwards: one product rebuilds all agents' stage values in the block, one `jax.vjp` of the running cost
    on them, and only the 7 x 7 cotangent of A is carried between blocks. No step is re-run.
  - It is the same gradient. diffrax's PID controller stop-gradients its step-size factor, so both passes
    differentiate the discrete solve on its accepted steps. Tested to 1e-10 relative: gains and initial
    states, vmap over a batch, several blocks, and sharded over 4 devices.
* Block size, in single runs at N = 1024 (value+grad / forward):
  - 2^20 stage values (S = 28 steps): 3.7x;
  - 2^18 (S = 7), kept: 2.3-2.7x;
  - 2^17 (S = 3): 3.1x;
  - one step per block: 3.4x.

  Larger blocks leave the cache, and smaller ones pay XLA's per-op overhead.
* Profile at N = 16384 (3 h horizon): the reverse pass is the running cost's vjp over 6 x N stage values per
  step. Its largest single op (14 % of the op time, 3.0 ms a step) is the fusion that computes dZ, the
  cotangent of the stage values, written transposed for the product Y^T dZ. Not kept:
  - the stage values laid out agents-first: XLA transposed them back for the vmapped cost, 3.07x at N = 1024;
  - an `optimization_barrier` on dZ: the layout stayed the same;
  - a broadcast-multiply-sum instead of the product: 9 ms per block against 3 ms;
  - a product batched over the stages, with Y broadcast: dZ comes out in its natural layout, but its fusion
    still takes 2.3 of the 3.0 ms (it is the running cost's elementwise backward itself). 8 % faster at
    N = 16384, slower at N = 1024 (3.1x against 2.5-2.7x).
  - `jax.checkpoint` with nothing saved on the per-stage cost: no change;
  - a hand-written backward of the cost (the closed form's linear parts by hand, the drift's vjp by JAX):
    the same gradient to 5e-15, about 11 % faster at N = 16384 in one profile, with the transposed write of
    dZ still the largest op.
* So at large N the ratio is bound by the backward of the running cost over 6 x N stage values per step:
  3.4-3.7x at N = 65536 (one timing per full run).
* `python -m tuning.optimize --agents 64` now takes 32 s wall with 0.77 GB peak (40-50 s and 1.0 GB before).
  It gives the same result: validation loss 0.0595996 -> 0.0398509.

Fifth session (forward and start-up targets):
* Per-op profile of a FusedTsit5 step at N = 16384 (a `jax.profiler` trace read back with
  `jax.profiler.ProfileData`): 2.6 ms per step, of which the error norm took 0.78 ms. diffrax's default
  norm sums each leaf of (q, p) separately, and XLA fused each leaf's scaling (a division by
  atol + rtol max(|y0|, |y1|)) into its own YNNPACK reduction, 0.39 ms per leaf. `fj.rms_norm` joins the
  leaves first: one elementwise pass and one reduction, 0.27 ms together. Every default controller uses
  it. One orbit at 128x128: 0.57 against 0.69 s in one process, the same 301 steps.
* The rest of that step was memory traffic: 5 stage combinations reading up to 6 stage rates each, 6
  (N, 6) x (6, 6) products, the y1 / error combinations, NaN checks and accept/reject selects. That is
  about 70 passes over the 0.8 MB state, at about 28 GB/s. XLA turns an elementwise form of the
  products back into dots (same time).
* `AffineTsit5`: in closed form every agent's rates are `linear(q_i - Z_i, p_i) + r_i forcing(t)`, with
  one linear map shared by all agents, so a Tsit5 step is linear in each agent's (q_i - Z_i, p_i, r_i).
  - The 7 stages run on 2n + 1 = 7 basis rows, with the forcing at the 7 stage times in one batched call.
  - One (N, 7) x (7, 12) product applies the step's increment and error estimate to all agents.
  - Same steps; states agree to 3e-12 km (round-off); same dense output and gradients.
  - One orbit in one process: 0.15 against 0.60 s (FusedTsit5) at 128x128, 0.015 against 0.037 s at 32x32,
    0.004 against 0.008 s at 8x8.
  - It is the default wherever the closed form applies. The tuning loss cannot use it: its running cost
    is not affine in the state (u contains grad U(q)).
* M0^-1 was an LU inverse at every use, at every stage of every step: XLA does not hoist it out of the
  solver's while loop, and each use was traced and lowered again. `Network.with_mass_inverse()` computes
  it once per solve, inside the trace, so derivatives with respect to M still flow (tested against
  central differences). The 128x128 solve program compiles in 0.85-1.0 instead of 1.2-1.4 s.
* Start-up of `python -m formation_jax.simulate --mesh 128x128` with an empty cache took 4.0-4.3 s:
  - import 0.9 s;
  - XLA compiles 1.8 s: the solve 1.2 s and 29 small programs 0.6 s;
  - lowering 0.4 s, tracing 0.3 s;
  - the solve itself 0.17 s.

  The small programs were one-off, and each is now avoided:
  - the loop constants (0.18 s): now solved in NumPy;
  - about ten `jnp.asarray` conversions of NumPy arrays (jax 0.10 compiles a one-op program per shape):
    now `jax.device_put`;
  - the reference at t0, evaluated eagerly as about ten one-op programs (0.25 s): now one jitted call;
  - the save grid, the success flag and the command's error norms: now in NumPy or in the solve program;
  - u on the save grid, which the command only writes with `--out` / `--plot`.

  Six small compiles are left, and a cold run takes about 3.0-3.4 s in the machine's faster phases.
* `--xla_cpu_use_fusion_emitters=false` (XLA's older loop emitters) speeds up compiling: the solve
  compiles in 0.77 against 1.18 s, and the cold simulate command takes 2.95 against 3.4 s. But in
  alternated whole-process runs the Monte Carlo command went from 11.4-11.8 s to 12.6-13.8 s (the
  gradient worker from 13.8-14.0 to 11.3-12.5 s). Not adopted: it would be a per-command XLA flag chosen
  to move one benchmark row.
* Not kept:
  - XLA's optimisation level 0: compile 0.65 s, but the solve ran 3.4x slower;
  - disabling LLVM's expensive passes, or changing the codegen split count: no change.
## History of full runs

Full runs of `python -m benchmarks.run` and what moved between them (the tables above are the latest):

* 2026-12-15 00:33 and 00:51 UTC: whole process cold 2.52x and 3.04x the peer; gradient / forward
  2.67x at N = 1024 and 3.42x at N = 65536, before the reverse pass built the running cost's inputs
  from one product per stage.
* 2026-12-15 03:30 UTC, after that change: every target met; gradient / forward 1.81x (N = 1024) and
  2.02x (N = 65536); the cold whole process only just, 3.01x, in a slow spell (the peer took 12.6 s).
* 2026-12-15 04:04 UTC, after the mass inverse stopped importing SciPy: every target met; cold whole
  process 3.57x, warm 5.08x; gradient / forward 1.82x and 1.97x.

Off the ideal network (`--only fixed`, 128x128, one orbit):

* 2026-12-17 13:46 UTC: solve vs peer delayed 19.8x, sampled 27.4x, estimated 12.1x, drops 6.7x,
  saturation 13.5x, the combination 9.2x.
* 2026-12-17 18:18 UTC, after the estimated links' neighbour mean took a materialised argument (the
  other settings' programs unchanged): estimated 5.50 -> 3.46 s (24.5x). The peer took 25-58 % longer
  than at 13:46 in every row (delayed 64.2 -> 80.3 s, saturation 127.3 -> 200.6 s) while ours moved
  by -32 % to +4 % with the same programs, so this run's other ratios (delayed 23.8x, sampled 51.1x,
  drops 8.9x, saturation 25.7x, the combination 16.0x) are flattered by a slow spell of the peer;
  only the estimated row's own time moved with the code.
* 2026-12-17 21:07 UTC, after the per-edge values moved to mesh slots (ef3c709; the window change
  below included, the delayed-with-drops window forcing not yet): drops 19.5 -> 13.6 s (15.8x; 12.8x
  against the 18:18 peer time). The machine was slower than at 18:18 for the unchanged programs: the
  peer took 7-47 % longer (delayed 80.3 -> 93.2 s, drops 173.6 -> 214.4 s) and ours 0-42 % (sampled
  1.43 -> 2.03 s, saturation 7.81 -> 10.5 s; delayed, whose window shrank, stayed at 3.38 s). Ratios:
  delayed 27.6x, sampled 51.4x, estimated 24.0x, drops 15.8x, saturation 22.2x, the combination 14.5x.
* 2026-12-17 23:32 UTC (the delayed-with-drops window forcing in): delayed 34.2x, sampled 25.6x,
  estimated 23.2x, drops 13.5x (10.33 s), saturation 27.1x, the combination 12.7x (11.18 s).
* 2026-12-18 06:46 UTC, after drops with ideal links step the agents' errors and the noise is drawn
  by Box-Muller (both below): drops 10.33 -> 4.37 s (32.9x), the combination 11.18 -> 9.11 s (16.6x).
  The unchanged programs moved both ways with the machine: delayed 2.08 -> 4.33 s (20.2x), estimated
  3.26 -> 4.62 s (18.7x), sampled 3.07 -> 1.60 s (53.5x); the peer 71-76 -> 86-87 s there.
* 2026-12-18 07:46 UTC, the same code (442c9eb), the table above: delayed 31.3x (2.07 s), sampled
  31.5x, estimated 25.0x, drops 26.7x (5.74 s), saturation 18.1x (11.56 s against 6.49 s an hour
  before, with the same program), the combination 18.3x (7.99 s). In the two runs every row but the
  combination reached 20x once at least; drops in both; the combination 16.6x and 18.3x.

A cold run of ours spends about 1.4 s importing jax and diffrax, 1 to 1.7 s in XLA's compile, and
0.16 s in the solve. Ratios move between runs on this machine: the same job's time varies by up to 2x
between processes, more in slow spells. With the defaults (1001 saves at rtol 1e-8),
`formation_jax.simulate --mesh 128x128` takes 9-10 s cold and warm alike, so there the compile is a
small part.

## The fixed-step simulator (off the ideal network)

Before its own section (above), measured by hand at N = 16384 (128x128, paper gains, one orbit, 201
saves): `--comm delayed --delay 0.05` took 70 s for the whole process (59 s compiled solve, 2400 RK4
steps) against 61 s for a vectorised NumPy fixed-step RK4 on the same dt; `--gain-spread 0.2` (per-agent
gains, explicit loop) took 151 s whole process (10.5 s compiled solve) against 28 s for a SciPy
version. On 2026-12-16, with the old and new code alternated in one process (FixedStep's loss, 1.2 h,
128x128), and the pieces of one evaluation timed alone:

* One evaluation of the estimated mode cost 1.1 ms: `feedback()`'s five (N, 3) x (3, 3) dots 0.62 ms,
  the drift 0.23 ms (two dots and grad U), three neighbour means 0.16 ms, u_ff 0.10 ms. An (N, 3) x
  (3, 3) dot costs 0.065 ms, the same product as three column updates 0.033 ms (a copy's time); five
  products in one expression 0.71 against 0.076 ms.
* Column updates alone made the step 7x slower (4.35 -> 29.8 ms/step): XLA fused the now cheap
  elementwise vector field into every later RK4 stage and the final combination, recomputing it.
  `lax.optimization_barrier` on each stage's output: no change. The stages as a 3-iteration
  `lax.scan` (each computed once): 2.33 ms/step, compile 1.9 -> 1.0 s. Dots inside the stage loop:
  6.7 ms/step. Kept: column updates and the stage loop.
* The received forcing stored in the delay buffer once per step (delayed 5.47 -> 1.90 ms/step with the
  above) and with each sample (sampled 6.81 -> 2.49 ms/step); the symbolic cancellation of grad U with
  an exact model.
* Packets under `lax.cond` instead of always evaluating a packet and a second RK4 sub-step: sampled
  (201 saves, one orbit) 6.46 -> 3.65 s, drops 51.4 -> 45.9 s.
* The delay buffer: the RK4 stage loop held the whole (slots, N, 3) buffer, so XLA copied it twice per
  step to update it in place (jax.profiler trace, 2 x 6.3 MB per step at 128x128). Now each step
  gathers the 5 rows its reads can touch; the 4-point interpolation as 4 dynamic slices (elementwise)
  instead of a gather and a (4,) x (4, 3N) dot: 1.74 -> 1.38 ms/step, one process. A buffer holding
  every row twice (so that the window is one dynamic slice, two writes per step): 1.95 -> 2.74 ms/step,
  not kept.
* With shared gains and mass, one neighbour mean of K q - F M^-1 p + pdot instead of three.
* The RK4 stage loop unrolled (`lax.scan(..., unroll=3)`) for small problems: value+grad of the
  robust loss at 8x8, batch 4, 2 h, estimated links: 1.28 s against 0.138 s with the loop (delayed
  1.54 against 0.201 s). The loop is kept at every size. The robust tuner's 0.9 s per optimiser step
  (one orbit, batch 4) is about 350 us per RK4 step forward and backward on 256 agents: per-step
  overhead, not arithmetic.
* Left slow: the ideal links with drops (the masked loop by topological levels, 255 sequential levels
  with gathers at 128x128, at every evaluation) and with saturation (the nonlinear forward substitution,
  the same structure). Not tried yet: the masked loop as the mesh's wavefront solve with per-packet
  weights (0.75 ms per solve, about 4x fewer than the levels' gathers).
* 2026-12-16 19:05 UTC, `python -m benchmarks.run --only fixed` (the section above, first run): the
  compiled solve 18.3x the peer delayed, 19.5x sampled, 12.2x estimated, 3.3x drops, 6.6x saturation,
  8.7x delayed + saturation + noise; the whole process 3.0x to 7.1x. The estimated mode's main fused
  evaluation is 0.22 ms of its 0.5 ms per stage (profile); drops and saturation are the sequential
  loops above.
* 2026-12-17, the robust tuner's step (8x8, batch 4, one orbit, estimated links, one process): the
  forward loss 0.193 s, its value and gradient 0.88 s (4.6x: the checkpointed step recomputes the
  forward), one state alone 0.061 s (so the batch of 4 costs 3.2x one: arithmetic, not overhead, at
  this size). A run is 96 such steps, 1.3 s each with the guards and validation: 106-141 s whole.
  Without the `jax.checkpoint` on the step (every stage kept: it fits at this size) the value and
  gradient took as long (estimated 1.11 s with it, 1.25 s without; delayed 1.20 and 1.25 s; the
  same gradients), so the recomputation is not what costs: the reverse pass of the step itself is
  5-9x a forward step. Not kept.
* 2026-12-17, the best identical gains (`tuning.best_identical_gains`): optax's L-BFGS with its zoom
  line search under `lax.while_loop` took 4.2-4.8 s (43 iterations, mostly compiling the loop);
  SciPy's BFGS on a jitted value and gradient 3.4 s (95 iterations, 0.07 s of them); kept the
  latter. The same minimum 0.0398485 from the paper's gains and 6 random starts. Eager
  `jax.hessian` of the nonlinear Hill potential took 2.5 s of it (0.3 s jitted: now jitted in
  `fj.control_deviation_matrix`).
* 2026-12-17, the test suite: XLA's `--xla_llvm_disable_expensive_passes=true` (tests/conftest.py)
  cut the adjoint and reduced-loop tests from 83 to 67 s and the notebooks from 151 to 143 s (serial),
  with bit-identical trajectories; `--xla_backend_optimization_level=1` on top and the legacy
  (non-thunk) CPU runtime changed nothing in a 20-run SAS sweep (25.0, 22.7, 22.8, 24.7 s).
  A fixed-step program compiles in 0.8-1.0 s whatever N (8 to 1024): its HLO is about 2700 lines.
* 2026-12-17, session 13, profiled with `jax.profiler` (perfetto trace, time per XLA op per step):
  * XLA's CPU backend hands reductions to YNNPACK, which is slow here: max_i |(qt_i, pt_i)| at
    N = 16384 took 350 us (99 us with `--xla_cpu_experimental_ynn_fusion_type=-reduce`), and the
    step's sup of it was 474 us of a 2.75 ms estimated-mode step at 128x128. Even the sum over a
    row's 3 components is a YNN reduction. Now the sup is each agent's own running max, carried
    elementwise and reduced once at the end; the tuning cost is an RK4 state per agent, summed
    at the end; squared norms are column products. Same sup, cost to round-off. Estimated mode at
    128x128 (0.6 h, best of 8, old and new code in alternating processes): 3.27 / 3.13 ms per step
    before, 2.88 / 2.45 after. The XLA flag itself was not kept (it would have to be set before JAX
    starts, for the user's whole process).
  * Drops and saturation with ideal links on a mesh now use the network's wavefront solver with
    the links' weights given per evaluation (`WavefrontSolver.solve(b, edge_w, post, args)`)
    instead of topological levels that scatter into an (N, 3) carry. At 128x128 (0.6 h, best of 3,
    alternated): drops 16.8 -> 13.4 and 18.8 -> 15.2 ms per step; saturation 13.4 -> 10.0 and
    12.4 -> 11.5. That is less than the solve alone promised: XLA fuses the computation of the
    post's arguments (drift, the unsaturated control) into the gather that lays them out by
    wavefront, and runs it element by element (1.2 ms per evaluation). A shear (pad, reshape,
    slice) instead of the gather: the same fusion, into the transpose (1.3 ms), and the
    per-agent-gains adaptive run no faster (0.85 against 0.62 s); `lax.optimization_barrier`: XLA
    removes it before fusion. Not kept.
  * The saturated loop's padding cells see zero controls, where the norm saturation's
    gradient was 0/0: NaN gradients. `Saturation("norm")` now takes the root of a safe value
    (a test differentiates through the wavefronts).
  * The robust loss's reverse pass (estimated links, one orbit): value and gradient 6-9x the
    forward at N = 1024 (one state) and 7-10x at 8x8 with 4 states; delayed 12x at N = 1024. The
    trace shows 900-1350 XLA ops per step backward against 190 forward, each about 1 us at these
    sizes: the pass is op-bound. Tried, none kept: a custom VJP for the 3x3 products (the pads of
    the column slices' transposes go, 1355 -> 904 ops per step, time unchanged); products as a
    broadcast-and-reduce (the forward 4x slower); `jax.checkpoint` around each RK4 stage (value and
    gradient 2-2.5x slower); forward mode over the 15 shared-gain parameters (`jax.jvp` under
    `vmap`: 32x the forward at 8x8, batch 4); components-major (3, N) arrays (a chain of products
    and its gradient: no better at N = 1024 or 16384).
  * Tuning on a coarser grid: `python -m tuning.optimize --agents 64 --comm estimated
    --filter-tau 0.05 --dt 0.0125` converged after 105 steps in 73.0 s whole process (0.52 s median
    step) against 146.8 s at the default dt (97 steps, 1.32 s; the same session). The final gains
    evaluated on the validation states at dt = 0.005 h: loss 0.047967 against 0.047965 for the
    gains tuned at 0.005 h. Not made the default (still over 60 s, and the delayed mode's loss is
    first-order in dt: 0.6 % off at 0.0125 h).
  * The delayed mode converges at first order in dt (docs/model.md, the fixed-step simulator):
    the 8x8 loss moves by 3.2e-3, 1.6e-3, 7.9e-4, 3.9e-4 as dt halves from 0.01 to 0.000625 h;
    the estimated mode at fourth order (9.9e-5, 4.7e-6, 2.6e-7, 1.5e-8). The sent acceleration
    jumps at t = 0 and at multiples of the delay, and steps are not split there. The peer has the
    same semantics on the same grid, so it agrees to round-off and cannot show it.
  * Packet drops: the per-edge means (`jax.ops.segment_sum`, a scatter-add: 0.28 ms for (E, 3) at
    128x128, 0.23 ms each in the trace, two or three per evaluation) are one gather per in-edge slot
    (0.13 ms). Drops at 128x128: 8.8-9.0 -> 7.6-7.7 ms per step (alternated runs, in a faster spell
    of the machine than the wavefront numbers above).
  * Still where the time goes (traces at 128x128): saturation, the fused gather of the loop's
    arguments above (1.2 ms of an evaluation) and 255 row steps of about 7 us (the row's fusion,
    stacking the row, two carry copies); drops, the same plus the packet (`cond`, 0.8 ms per
    step); delayed with saturation and noise, the noise draw (threefry, 1.4 ms per packet at
    N = 16384; the stream is fixed by docs/model.md); estimated, the evaluation's main fusion
    (0.37 ms) and 12 copies of (N, 3) carries per step (about 0.3 ms).
* 2026-12-17 04:32 UTC, `python -m benchmarks.run --only fixed` after the changes above: the
  compiled solve 17.6x the peer delayed (18.3x before: no change there but the reductions, within
  the machine's noise), 23.6x sampled, 13.6x estimated (12.2x), 5.0x drops (3.3x), 10.4x
  saturation (6.6x), 10.5x delayed + saturation + noise (8.7x); the whole process 3.3x to 7.9x.
* 2026-12-17, the default SAS sweep (`FORMATION_JAX_CACHE_DIR=off /usr/bin/time python -m
  formation_jax.scalability --out DIR`: chains and meshes of 16 to 10^4 agents, four modes, 48
  runs): 141.6 s whole process and 0.85 GB (the performance issue measured 7 minutes). The runs'
  own times add up to 136.7 s: 1.2 s each below 1024 agents (compilation), and 90 s for the 16
  runs at 4096 and 10^4 agents. The target is 2 minutes.
* 2026-12-17, the fixed-step simulator's ideal links in the paper's setting (exact model, shared
  mass and gains, no noise or saturation) take the loop's closed form (`Network.accelerations`)
  instead of the wavefront solve at every evaluation: 100x100 one orbit 9.24 -> 4.12 s (c_N
  equal to 15 digits, the final error to 1e-14; a test compares it with the explicit loop on a
  300-agent chain). The default SAS sweep: 141.6 -> 127.8 s whole process (the ideal runs 41.8 ->
  27.3 s; every c_N within 1.1e-14 of the previous run's). Still over the 2 minutes.
* 2026-12-17, the wavefront loops' arguments materialised before the layout gather, by a dot with
  the identity (XLA on CPU always writes a dot's output to a buffer; exact for finite values):
  128x128, 0.6 h, best of 3, alternated with the previous commit: drops 7.4 / 8.3 -> 6.3 / 6.5 ms
  per step, saturation 6.2 / 5.9 / 5.5 -> 5.4 / 5.4 / 5.2. The same identity dot on the network's
  own loop solve in the adaptive explicit loop (per-agent gains, 128x128, 1.2 h) made that one
  slower (0.38-0.40 -> 0.41-0.47 s), so it is only used by the fixed-step loops.
* 2026-12-17 05:44 UTC, `python -m benchmarks.run --only fixed` on the final code of the session
  (after the materialised arguments): the compiled solve 18.7x the peer delayed, 24.0x sampled,
  12.9x estimated, 6.8x drops (18.7 s, 32.0 s at 04:32), 12.5x saturation (9.97 s, 14.5 s),
  8.9x delayed + saturation + noise; the whole process 5.0x to 7.8x in every row.
* 2026-12-17 10:15 UTC, `python -m benchmarks.run --only fixed` after the delayed mode became fourth
  order (its steps split at the multiples of the delay, a 10-row window), and with the solve's worker
  now setting XLA's elemental emitters as the commands do (it measured XLA's default before): the
  compiled solve 19.5x the peer delayed (3.57 s), 29.0x sampled, 13.0x estimated, 8.0x drops, 12.1x
  saturation, 8.8x delayed + saturation + noise; the whole process 6.2x to 8.9x. The peer's times
  were 10-27 % longer than at 05:44 in every row (61.9-158.7 s), a slower spell of the machine or
  its own extra split steps (delayed). A first run of the new delayed code under XLA's default
  emitters (stopped after three rows) took 4.84 s for delayed against 62.7 s for the peer (13.0x):
  the new delayed step is +14 % with the elemental emitters (above) but about +50 % with the
  fusion emitters, which library users get unless they set the flag.

### The explicit loop: per-agent gains, masses, model mismatch (2026-12-17)

- The peer (`benchmarks.peer.PeerNetwork`) gained per-agent gains and masses and the CW controller
  on the nonlinear truth (`PeerNetwork.hetero`, `--gain-spread`, `--mass-spread`, `--model cw`); a
  test holds its accelerations and controls equal to the network's in all of them
  (`test_explicit_loop_accelerations_match_the_numpy_peer`), and both runs end at the same final
  error to 9 digits (the section above). The CW controller at 128x128 ends 333 km off: the mesh's
  formation spans 1270 x 2540 km, where the linearisation no longer holds; both implementations
  agree on it.
- Found while writing that test: `Gains` with per-agent K and Rbar but a shared Jbar raised in
  `Jbar - Rbar` under `jax_numpy_rank_promotion='raise'`; `Gains.F` broadcasts them now.
- Where an evaluation's time goes, per-agent gains at 128x128 (standalone jitted pieces, best of 30):
  the whole vector field 0.95-1.2 ms, of which the wavefront loop solve 0.42 ms (1.6 us for each of
  its 255 rows) and the right-hand side b 0.6 ms (two per-agent 3 x 3 products 0.13 ms each, two
  neighbour means 0.065 ms each); inside the adaptive solve 1.46 ms per evaluation. The peer takes
  4.9 ms per evaluation, and RK45 needs 24 % more steps than Tsit5 at rtol 1e-8.
- Tried, not kept:
  - unrolling the wavefront scan (2, 4, 8, 16 rows per iteration): 0.45 -> 0.41, 1.09, 1.11, 2.46 ms
    per solve;
  - the per-agent 3 x 3 products as column updates (elementwise, as the fixed-step simulator does)
    instead of a batched `einsum`: alone 0.13-0.16 -> 0.09-0.13 ms, but in the adaptive solve slower
    (alternated with the previous commit: masses 9.8 / 10.2 -> 11.7 / 11.9 s, gains 6.7 / 7.4 ->
    7.3 / 7.7 s).
- Kept: closed-form gradients of the CW, Schweighart-Sedwick and mass-scaled potentials (autodiff per
  agent before): the CW controller on the nonlinear truth 9.8 / 9.8 -> 9.2 / 9.4 s in the same
  alternated runs.
- The whole process (`--gain-spread 0.2`, 17.6 s under cProfile): the solve 12.4 s (8.4 s running,
  2.0 s compiling, 1.6 s tracing), c_N from the trajectory 2.4 s, imports 1.4 s. c_N
  (`fj.amplification`) is now one compiled program where the arrays are instead of NumPy on host
  copies: 0.11 s on a first call at 128x128 with 201 saves (0.95 s before), the same value to every
  digit; the whole process 14.2 / 15.3 s in two runs afterwards (17.2 s in the section above).
- 2026-12-17 08:41 UTC, `python -m benchmarks.run --only explicit` on the session's final code (the section
  above; the first run, 07:41 UTC, before the potentials' gradients and the compiled c_N): the compiled solve
  3.9x the peer with per-agent gains (4.3x; the peer took 23.8 s against 29.8 s, ours 6.10 against 6.99 s),
  3.0x with masses (2.7x), 3.1x with the CW model (2.6x; 8.51 -> 6.83 s); the whole process 13.0-13.3 s
  (15.1-17.2 s), 1.5x-2.0x the peer's.
- What would meet the issue's 10x: with the controller's model equal to the plant, per-agent gains
  and masses still leave every agent's error on its own in the coordinates ((I - W) q, (I - W) M^-1 p)
  (the loop's (I - W) cancels as in the closed form; only M_i, K_i, F_i act per agent), so the loop
  solve would be needed once per step (for the error estimate in the state's own coordinates), not
  at every stage. Not started. The mismatched model has no such structure: there the evaluation
  itself (0.6 ms of b) has to get cheaper.

### XLA CPU's elemental emitters for the fixed-step commands (2026-12-17)

- `--xla_cpu_use_fusion_emitters=false` (XLA's older elemental code generator for loop fusions),
  first tried for the test suite (above). At 128x128, one orbit, compiled solve, two alternated
  processes each: delayed 3.21 / 3.81 -> 3.02 / 3.42 s, drops 18.7 / 20.4 -> 17.1 / 19.8 s,
  per-agent gains (adaptive, explicit loop) 6.96 / 7.91 -> 6.53 / 7.94 s, but the paper's setting
  (adaptive, `AffineTsit5`) 1.21 / 1.26 -> 1.45 / 1.46 s.
- The default SAS sweep (`FORMATION_JAX_CACHE_DIR=off /usr/bin/time python -m
  formation_jax.scalability --out DIR`), two pairs in alternating order: 121.1 / 118.0 s with XLA's
  default, 96.9 / 96.4 s with the flag, every c_N equal within 2.7e-16 (relative); the runs' own
  times add up to 116.0 against 92.1 s, lower at every size (e.g. the chain of 4096, delayed,
  3.1 -> 2.2 s), so it is faster to compile and to run. The sweep command sets it
  (`formation_jax.cli.use_elemental_codegen`, before JAX starts); it is now under the performance
  issue's 2 minutes (127.8 s in the last session, 7 minutes when the issue was written).
- Robust tuning `python -m tuning.optimize --agents 64 --comm estimated --filter-tau 0.05 --no-plot`
  (cold cache): 145.0 s with XLA's default, 110.3 s with the flag, one run each, the same 96 steps,
  validation loss 0.047965 and c_N 1.723 -> 1.63. The tuning command sets it when the setting is not
  ideal. Still over the issue's 60 s. `python -m benchmarks.run --only tuning` after the change
  (08:01 UTC, the section above): estimated 119.8 s (126.7 s in the last session), delayed 95.1 s
  (110.1 s), the same steps and losses; the machine's speed moved by about 1.3x during the day.
- `python -m formation_jax.simulate --mesh 128x128 FLAGS --num-saves 201 --out F` (cold cache), the
  simulate command setting it in a non-ideal setting against `XLA_FLAGS=--xla_cpu_use_fusion_emitters=true`
  (XLA's default kept), alternated, two runs each: `--drop-prob 0.1` 28.6 / 29.3 -> 25.4 / 24.8 s,
  `--comm delayed --delay 0.05` 10.0 / 9.8 -> 11.3 / 9.1 s (no difference within the noise); the
  trajectories agree to 4e-16 relative (q), 3e-14 (u). The command sets it in non-ideal settings.
- `python -m tuning.montecarlo --agents 64 --samples 256 --comm delayed --delay 0.05` (cold cache),
  alternated: 10.0 / 9.8 s with the flag against 11.8 / 9.7 s without, no difference within the noise.
  The command sets it in non-ideal settings all the same, so that the four commands use the same code
  generator in a given setting (the two generators round differently in the last bit).
- Not set for library users (it would have to be in `XLA_FLAGS` before their process starts JAX) nor
  for the commands on the ideal network, whose adaptive run in the paper's setting it makes slower.

### The tuner's optimiser: L-BFGS with a guarded line search (2026-12-17)

- Adam (`--method adam`) took 71-96 steps and needed a 20-step window to tell a plateau. The
  training loss is deterministic (a fixed batch of initial states), so quasi-Newton steps with a
  line search fit it: `optax.scale_by_lbfgs` gives the direction, the guard (Hurwitz and contractivity
  checks, up to six halvings) now also requires Armijo's decrease, and the window is 5 steps.
- First tried by hand on the estimated setting (one process, 60 iterations): 87 loss evaluations,
  the training loss within 1e-3 of its plateau after about 24 iterations; the validation loss 0.04812
  against Adam's 0.04797. Kept as the default; the whole runs are in the section above (ideal 29.2 ->
  20.6 s, estimated 102.1 -> 43.4 s).
- On a quadratic with condition number 100 in the 15 shared-gain parameters, unit L-BFGS steps from
  optax and from a hand-written two-loop recursion gave the same iterates (1.2e-5 after 30 steps):
  L-BFGS with a backtracking (not exact) line search does not end in 15 steps there; a test holds
  the guarded version to 1e-6 in 60.
- Delayed links (old delay scheme, first order): L-BFGS stalled after 88 steps at validation loss
  0.717 (Adam had converged at 0.852). At the stall, along steepest descent the loss's slope is
  -4.82 (the gradient's, checked by differences to 2.5 % at a step of 1e-5), but a step of 0.01
  already raises it and 0.1 makes the run diverge: the iterate sits where the loss rises steeply,
  and the guard's smallest step (2^-6 of a unit step) cannot follow.
- Tried and not kept: training the robust loss on a coarser grid (`--dt 0.01`) with the new delay
  scheme: converged after 145 steps in 142 s against 158 steps and 274 s at 0.005 h (one run each),
  but then the loss the run reports is the coarse grid's; not the default.

### Delayed links at fourth order (2026-12-17)

- The sent acceleration jumps at t = 0 and, link by link, at every multiple of the delay; RK4 steps
  crossed those jumps and the buffer's cubic reached across them, so delayed runs converged at first
  order. Prototyped in the NumPy peer first (3x2 mesh, a sixth of an orbit): the final state changed
  by 4.9e-4, 2.5e-4, 1.2e-4, 6.2e-5 km as dt halved from 0.01 (old) against 5.3e-9, 3.3e-10, 2.0e-11,
  1.3e-12 with steps split at the multiples of the delay and cubics within one piece. The pieces
  without the split stay first order (4x3 mesh, 1.9737 h: 1.1e-3, 5.6e-4, 2.7e-4).
- Kept in both implementations. The 8x8 tuning loss (paper gains) now moves by 3.6e-5, 2.0e-6,
  1.2e-7, 7.1e-9 as dt halves from 0.01 (3.2e-3, 1.6e-3, 7.9e-4, 3.9e-4 before); it changed by
  0.27 % at the default step (1.06602 -> 1.06888, the old scheme's error). The robust tuner with
  delayed links then runs 158 steps (88 before) to a lower loss (0.581 against 0.717).
- With packets (drops, noise) a delayed run stays first order: drops every 0.03 h with probability
  0.2 changed the final state by 1.6e-2 and 8.4e-3 km as dt halved.
- A fast filter diverged silently: `--comm estimated --filter-tau 0.001` at the default step
  (|lambda dt| = 5 for the filter's pole) ended 2e228 km off. The step is now capped at tau / 2.
- The cost at 128x128, one orbit, 201 saves (`fj.simulate` compiled, three calls, two processes of each
  alternated): old scheme 3.17 / 3.19 and 3.08 / 3.11 s, the new one 3.52 / 3.62 and 3.57 / 3.52 s
  (+14 %: a split step every 10 steps runs a second RK4 step, and the window is 10 rows instead of 5).
  Tried, not kept: each RK4 (sub)step gathering its own 5-row window at the node its piece starts
  from: 4.24 / 4.33 and 4.41 / 4.30 s, slower.
- The split costs compile time: an 8x8 delayed `FixedStep` loss compiles in 1.05 s (0.54 s before)
  and its gradient in 6.44 s (2.92 s); with noise (packets: the split at the packet and at the
  delay's multiples, four RK4 copies in the program instead of two) 3.30 s (1.67 s) and 17.6 s
  (9.3 s). With packets the steps are now split at the packets only (such runs stay first order
  anyway): 2.64 s and 12.1 s in one measurement, 1.94 s and 9.40 s in another a few minutes later
  (compile times vary by about 30 % here). Tried: the two parts as a two-iteration `lax.scan` over
  one RK4 step (one copy in the program instead of two): 0.90 s and 5.47 s against 0.86 s and
  5.46 s for the two copies, measured back to back, so the second copy is not what costs. Without
  the split (the same program with `breaks` off) it compiles in 0.62 s and 2.88 s, as before the
  change (0.56 s and 3.11 s in the same minute): what costs is an RK4 step under `lax.cond` in the
  differentiated step, in either form. Not solved yet. The test suite's delayed tests are compile-bound,
  so they got slower too (the sweep of 8 delays 8.2 -> 13.8 s, serial).

### Split steps as scan iterations (2026-12-17, afternoon)

- The RK4 step under `lax.cond` (previous entry) is gone from runs without saves: `FixedStep`'s
  scan now runs `num_steps + Plan.splits` sub-steps, each one RK4 step from the carry's position
  (`k`, the fraction `off` of step k already done) to the next event or the next grid point. The
  plan counts the split steps when it is built (exactly for one period, bounded by
  ceil(T / min period) + 1 for a range); past the end an iteration is idle (a step of length 0,
  bit-exact). Packets take the same path, their update (one evaluation) still under `lax.cond`.
  Between saves (`fj.simulate`) the second part of a split step still runs under `lax.cond`:
  forward only, where a step without a split costs one RK4 step.
- Compile times, 8x8, one orbit (`/tmp` script: `jax.jit(loss).lower(gains).compile()` and the same
  for `jax.grad(loss)`), the previous commit and this one alternated, two processes each:
  delayed 0.92-0.94 / 5.5-5.9 s -> 0.59-0.69 / 3.0-3.4 s (loss / gradient); delayed with drops
  (packets every 0.03 h) 1.6-1.9 / 11.0-12.5 s -> 1.0-1.3 / 5.7-6.9 s; sampled 0.75-0.87 /
  5.3-5.5 s -> 0.53 / 3.0 s. Run times unchanged within the noise (the 8x8 delayed gradient
  350-450 ms either way, the 128x128 delayed and sampled `fj.simulate` 3.7-4.9 s and 2.5-3.3 s
  either way, best of two calls, alternated). Results move by round-off (1e-15 relative).
- The default suite: 357.6 s -> 313.3 s (`pytest --durations`, 231 passed).
- `--only tuning` afterwards (12:49 UTC, the table above): the ideal and estimated runs took the
  same steps to the same losses as in the morning, 15.8-38.9 s; the delayed ones took other paths
  from round-off changes: L-BFGS stalled after 130 steps at 0.661 (158 steps, 0.581 in the
  morning), Adam converged after 117 steps at 0.834 (200 steps, 0.796). Near the edge of the stable
  gains the delayed runs are that sensitive. 170.7 and 138.3 s: still over the 60 s target.

### The gradient of the fixed-step loss: where its cost goes (2026-12-17)

- At N = 1024 (32x32, 2 h, delayed 0.05 h) the gradient costs 9.5-12.5x its forward solve, at 8x8
  with a batch of 4 (the tuner's) 12x; the issue asks for 3x.
- Not the recomputation: without `jax.checkpoint` on the step the ratio is the same (12.5x).
- Profiled (`jax.profiler` trace, estimated 0.05 h at 32x32): the forward runs 86 kernels per step,
  the reverse pass 786, each about 1 us, at about the same time per kernel. The column slices of
  the elementwise 3 x 3 products (`_mv`) and of `_sq_rows` transpose into pads (143 per step, the
  largest group), the stage loop's residuals into dynamic-update-slices (118), plus copies (104).
- Tried, not kept:
  - a `custom_jvp` for `_mv` whose tangent is a dot (so its transpose is a dot, not pads): 786 ->
    543 kernels per step, but the 8x8 batch-4 gradient 1.05-1.30 s against 1.07-1.17 s, alternated;
  - RK4's stages unrolled instead of a 3-iteration scan: gradient 590 -> 960 ms (delayed), 544 ->
    1021 ms (estimated);
  - forward mode (the 15 shared parameters as 15 vmapped tangents): 17.8-19.9x the forward, worse
    than reverse mode.
- What would reach 3x: a hand-written adjoint of the linear closed loop (with an exact model the
  fixed-step dynamics are linear in the state for given gains) rather than the transposed
  elementwise program XLA gets from autodiff. Not started.

### Per-agent gains and masses with the exact model: the agents' errors (2026-12-17, afternoon)

- The remedy named in the explicit-loop entry above, done: with the controller's model equal to
  the plant every agent's error `[(I - W) q - c_q, (I - W) v - 1 qdot_r]` evolves by its own
  linear map A_i, per-agent gains and masses included, so `fj.solve` integrates the errors (one
  batched 6 x 6 product per evaluation, 0.40 ms at 128x128, against 0.95-1.2 ms for the explicit
  vector field) and solves the loop only at the saved points (`Network.from_error`, q and v in one
  call). The error control now applies to the errors rather than to positions of thousands of km,
  so the solve takes 208 steps instead of 757 (per-agent gains) and ends within 2e-10 km of the
  explicit loop's final error.
- `--only explicit` (about 13:15 UTC, the run before the table above): compiled solve 1.39 s against the peer's 27.5 s
  (19.8x) with per-agent gains, 1.33 s against 22.3 s (16.8x) with masses; the model mismatch row
  keeps the explicit loop (2.6x; 3.1x in the morning, the same code). Where the 1.4 s go (gains,
  standalone pieces): the error solve 0.84 s, the back-transform of 201 points 0.50 s; the
  controls of the saved points (`net.control`, the explicit loop) 0.53 s more inside `simulate`.
- The back-transform vmapped over the 201 points held 1265 MB peak against 559 MB for the explicit
  loop; one point at a time (`lax.map`) 590 MB, and no slower (1.87 against 1.96 s for the whole
  `fj.simulate`).
- The whole process is 9.9-10.2 s against the peer's 24.9-26.2 s (2.5-2.6x, the target is 3x).
  cProfile of `python -m formation_jax.simulate --mesh 128x128 --gain-spread 0.2 --num-saves 201`
  (10.4 s): imports 1.4 s, `simulate` 4.1 s (compiling and running), writing out.npz 3.4 s (five
  arrays of 201 x 16384 x 3 doubles, 400 MB, at about 120 MB/s). The peer's command writes no file
  and keeps no saved points, so the two processes do not do the same work there.
- Then the same for a controller model that differs from the plant in its potential only (the CW
  controller on the nonlinear truth): the errors feel M^-1 (grad U_model - grad U_plant)(q), which
  needs q, one loop solve per evaluation (0.58 ms of the field's 0.8-1.0 ms at 128x128, against
  1.22 ms for the explicit vector field). The reference's motion no longer sets the steps: 269
  instead of 694, the same final error to 2e-10 km. With shared gains and mass the map is one
  (6, 6) matrix (a dot instead of the batched einsum).
- `--only explicit` (13:23 UTC, the table above): 20.7x with per-agent gains, 15.9x with masses,
  7.8x with the CW model (3.12 s against 24.3 s; 2.6x with the explicit loop). Whole process
  2.2-2.6x against the 3x target; out.npz's 3.4 s of writing is in ours and not in the peer's.

### Saved points of the closed form's solve (2026-12-17, afternoon)

- Found while profiling `fj.simulate` in the paper's setting at 128x128 (one orbit, 699 steps): the
  forward rows above save two points (`SaveAt(t0, t1)`, no dense output), but any other save grid
  made `AffineTsit5` build Tsit5's seven per-agent stage increments (7, N, 6) at every step for the
  interpolation: `fj.solve` took 0.372 s with 2 saves, 0.874 s with 3, 1.015 s with 201 and 1.347 s
  with 801 (`/tmp` script, best of 3, one process).
- Kept: the dense output on the basis (`_RowTsit5Interpolation`: the 7 basis rows' increments and the
  rows x; a saved point is y0 + x @ (sum_s b_s kb_s)). The same solve: 0.369, 0.429, 0.523 and
  0.846 s. States on a dense grid equal `FusedTsit5`'s to 1e-10, gradients too
  (`test_network_default_solver_is_affine_in_closed_form_and_fused_otherwise`).
- The saved controls (`net.control` at every saved point) by `lax.map` instead of `vmap`, tried: with
  per-agent gains 2.0 -> 1.8 s and 1784 -> 1362 MB RSS for the whole `fj.simulate`, but the paper's
  setting 1.22 -> 1.31-1.36 s. Not kept (one path for both).

### The fixed-step gradient's kernels (2026-12-17, evening)

- Measuring: this machine ran about 2x slower this session (the ideal tuning runs, whose code did not
  change, took 34.1 and 38.6 s against 15.8 and 20.7 s in the morning), and unpinned processes of the
  same code varied 0.87-1.45 s. The A/B numbers below are processes pinned to one core
  (`taskset -c 1`), old and new alternated, best of 8 calls each: there the spread is about 10 %.
- The quantity: the tuner's training gradient (`Problem._vg`, 8x8, batch 4, one orbit, delayed
  0.05 h, 2368 steps), and its forward loss.
- Where the reverse pass's time goes (`jax.profiler` trace over 1 h, and the kernels in the compiled
  HLO's loop bodies): 574 kernels per step in reverse against 101 forward, each a few microseconds at
  this size. The largest groups: 112 pads per step (the column slices `x[:, j:j+1]` of `_mv` and
  `_sq_rows` transpose into one pad each), 96 dynamic-update-slices and 96 copies (the stage loop's
  stacked residuals and their zero buffers), 66 reductions (the gains' cotangents, per product with K
  or F, per stage), and a 10-iteration scatter-add loop (the transpose of the delay window's gather).
- Kept:
  - `_mv` and `_sq_rows` take their columns by `jnp.split`, whose transpose is one concatenate: pads
    per step 112 -> 13. Gradient 1.30-1.42 s -> 0.99-1.00 s.
  - The feedback `f - K q + F v` with the leaders' forcing and the followers' offsets as one product
    with K and one with F (five products before). Gradient 0.91-0.94 s. Kernels per step in reverse
    574 -> 442.
  - The forward is unchanged: the tuner's 0.096-0.10 s, and a 128x128 delayed one-hour `FixedStep`
    loss 0.50-0.53 s before and after. Losses are equal to 10 digits (1.0948623475); the suite passes.
- Tried, not kept:
  - Not carrying the running peak when only the loss is wanted: XLA already removes it (the same
    HLO).
  - Gains broadcast over the batch and the agents, so that their cotangents add elementwise instead
    of being reduced at every stage: 201 -> 152 kernels in the step's body, but 1.08 s against
    0.97-0.99 s (the per-agent paths cost more than the reductions saved).
  - Gains broadcast over the batch only (per-sample shared gains, the sum over the batch once at
    the end): 1.15-1.24 s against 1.10-1.29 s, within the noise of that hour.
  - The delay ring buffer with its first rows repeated after its end, so that every window is one
    slice (no scatter-add loop in reverse): the 128x128 forward doubled (0.50 -> 1.13-1.27 s; XLA
    copies the buffer at every step).
  - `jax.checkpoint` on each RK4 stage: 1.49-1.51 s against 1.0 s.
  - The stages unrolled, with or without `lax.optimization_barrier` on each stage: 2.0-2.1 s against
    0.84-1.29 s, and a slower forward (0.22 against 0.14 s).
  - `_mv` as a dot for shared matrices: gradient 1.31-1.40 s, the 128x128 forward 1.25-1.44 s
    against 0.53-0.56 s.
  - `_mv` as a broadcast product summed over the short axis: the 128x128 forward 4.0-4.3 s.
- At N = 1024 (32x32, 2 h, one state, `/tmp` script, pinned, old and new alternated): delayed
  gradient / forward 12.3-12.5x -> 7.8-8.3x (gradient 0.71-0.82 -> 0.49-0.50 s); estimated 6.8x ->
  5.4x (0.92 -> 0.54 s; one process each).
- Still about 9-10x the forward at the tuner's size. What is left is the stage loop's residuals and the per-stage
  reductions of the gains' cotangents: a hand-written adjoint remains the way to 3x.
- Tuning runs afterwards (`--only tuning`, 15:50 UTC, table above): estimated L-BFGS 25 steps in
  44.0 s; the delayed runs took another path again and hit the 200-step limit, L-BFGS at validation
  loss 0.464 (lower than any run before: 0.581 and 0.661), in 299 s (1.5 s per step, in the slow
  spell).

### The tuner on several CPU devices hung (2026-12-17, evening)

- Found while trying two CPU devices for the tuner's batch (`XLA_FLAGS=--xla_force_host_platform_device_count=2`):
  `python -m tuning.optimize --mesh 2x2 --horizon 1` hung in its first gradient, ideal or delayed,
  at HEAD and before. Narrowed down: the batch's loss and its gradient run; the gradient of the
  contractivity barrier (eigvalsh and complex solves, a function of the gains alone) inside the
  program of a sharded batch never returned, its forward did.
- Fixed: the barrier and its gradient are a program of their own, on one device, added to the
  batch's. The same run then gives the one-device losses (0.64307, 0.59918, 0.59498 for three steps
  on both). A test (slow suite, about 70 s) runs the tuner over two devices and compares its first
  loss with the one-device value.
- Found on the way: in the paper's setting the run ends by comparing its gains with the best
  identical gains; where those are infeasible (2x2 mesh, 1 h horizon) the comparison raised after the
  run, and gains.json was never written. The run now reports "no optimum to compare" with the reason
  and writes its results.

### Link models as modules (2026-12-17, 17:40 UTC)

- The fixed-step `rollout` was one 470-line function branching on the mode, drops, saturation,
  masses and noise in `evaluate`, `on_tick`, the initial state and the buffer update. Each setting
  is now a small module of `formation_jax/_channels.py` with its own state and pure `init`,
  `transmit`, `receive` and `on_packet` functions (`Ideal`, `Delayed`, `Sampled`, `Estimated`;
  `Drops` and `Sensor` compose with all of them), and `rollout` is the stepper (RK4, events, saves,
  cost), 250 lines with its docstring.
- Checked as a pure move: 104 configurations (4x3 mesh with every mode x drops x saturation x
  noise, saved and not; an 8-agent chain; per-agent masses and gains, per-agent gains, model
  mismatch) give bit-identical results and bit-identical gradients of the cost with respect to K,
  Jbar and Rbar before and after, and their jaxprs differ only outside the step loop (PRNG keys and
  an initial concatenate no longer built when unused, one M^-1 product more at t = 0 with per-agent
  masses and drops). So speed is unchanged by construction.

### Estimated links: the neighbour mean of a materialised array (2026-12-17, 18:10 UTC)

- Profiled the 128x128 forward (one hour, 200 steps, 21 saves, one core, `jax.profiler` trace):
  the estimated links' stage evaluation was one fused kernel of 0.52 ms, against 0.14 ms for sampled
  links. The difference is the neighbour mean of `K q - F M^-1 v + (v - w) / tau`, computed at every
  evaluation: fused into the mean's two shifted reads, and each 3 x 3 product reading three columns,
  the argument was recomputed for every element read.
- Kept: the argument is materialised first (`formation_jax._rows.materialized`, a dot with the
  identity, exact for finite values) in the per-evaluation mean of estimated links only. Old and new
  alternated, one core, best of 5 per process:
  - estimated, 128x128: 2.70-2.76 -> 1.99-2.02 ms per step (27 % less);
  - the tuner's estimated gradient (8x8, batch 4): 0.643-0.650 -> 0.606-0.612 s, its forward
    0.126-0.127 -> 0.113-0.115 s, the gradient's compile 8.4-9.6 -> 6.5-6.6 s;
  - N = 1024 (32x32, 2 h): forward 0.084-0.091 -> 0.071 s, gradient 0.407-0.413 -> 0.365-0.373 s;
  - `python -m tuning.optimize --agents 64 --comm estimated --filter-tau 0.05`, one cold run each:
    40.7 -> 38.5 s, the same 25 steps to the same validation loss 0.0481154.
  - Results move at round-off (XLA contracts the fused expression differently): at most 8.6e-14 of
    the largest value in the saved trajectories of the 4x3 mesh, 3e-15 in the gradients; the NumPy
    peer agrees as before (q 8.7e-17, p 1.1e-15, u 5.1e-14 of their largest values).
- Tried, not kept:
  - the same materialisation for the delay buffer's forcing (once per step): delayed links 7 %
    slower (1.63-1.65 -> 1.75-1.78 ms per step); the copy costs more there than the recomputation;
  - `F M^-1` formed once instead of two products per evaluation: no difference within the noise
    (2.79-3.18 against 2.89-3.06 ms per step);
  - other ways to materialise the argument, against 2.19 ms per step with the identity dot: a
    dynamic-update-slice into a buffer one row longer, then sliced (2.92-2.96 ms, XLA fuses it
    again), and a dot of the flattened array with the 1 x 1 identity (2.98-3.04 ms);
  - for the drops' masked loop (6.1-6.8 ms per step at 128x128 with `drop_prob` 0.1): the wavefront
    scan unrolled 2, 4 or 8 times was slower (7.4-8.0, 7.4-7.8, 9.0-11.5 ms per step); the wavefront
    rows updated in place in a `fori_loop` carry: no difference (5.65-5.83 against 5.62-5.67). Alone the
    wavefront solve of a 128x128 mesh takes 0.27 ms (1.06 us per wavefront); most of a drops
    evaluation (about 1.4 ms) is the per-edge gathers around it (what each edge holds, the in-edge
    sums), which a destination-major edge layout could make dense shifts.

### Per-edge values in mesh slots (2026-12-17, 19:40-21:50 UTC)

- Profile of the drops' evaluation (ideal links, `drop_prob` 0.1, 128x128): besides the wavefront
  solve (0.27 ms), the per-edge arrays in the network's edge order cost most of it: what each edge
  holds (`where(live, x[src], held)`, two (E, 3) gathers of 0.14-0.17 ms), the in-edge sums (one
  gather per in-edge slot) and a large fused kernel reading them.
- Kept (`formation_jax/_edges.py`): on a mesh the per-edge values are slot-major, slot k of agent i
  the edge from i - e_k (S = D N slots, the lower faces padding that receives zeros). A send is D
  zero-padded shifts of the grid, a sum over in-edges a sum over slots: no gathers. Other graphs keep
  the edge list. The packets are still drawn per network edge in the network's order, so both
  layouts see the same packets. With it:
  - each agent's sum of what its edges that are down hold is formed at each packet (`held_sum`),
    so an evaluation adds only the edges that are up (exactly the same sum on a 2-D mesh);
  - sampled links with drops form their received forcing at the packets (it was formed at every
    evaluation from the held samples);
  - the delay buffer's window is 5 rows instead of 10 (the first node of a read moves by at most
    one row over a step); a packet's read at a step's end, which may lie in the next piece of the
    signals, gets a window of its own, and a window carries its piece.
- Old (fd4a265) and new alternated, pinned to one core, best of 6 calls per process, best of 3
  processes, 128x128, 0.3 h, 21 saves, ms per step:

| setting | old | new |
|---|---|---|
| ideal, drops 0.1 | 6.54-7.70 | 5.39-5.96 |
| estimated, drops 0.1 | 5.64 | 4.78 |
| sampled, drops 0.1 | 2.72-2.84 | 1.34-1.51 |
| delayed | 2.58-2.62 | 2.08-2.22 |
| delayed, drops 0.1 | 17.5-17.9 | 16.4-16.7, then 12.9-14.0 |

  One ideal-drops evaluation alone (jitted, best of 200): 1.46-1.56 -> 0.93-1.17 ms. Delayed links
  with drops then formed every edge's delayed values at every evaluation (1.45 ms of a stage, of
  which 0.6 ms the four padded shifts). Now the step's window also holds, row by row, the forcing the
  edges that are up carry (linear in the rows; those edges change only at packets, where steps end),
  and the stages read it like the forcing without drops: 16.4 -> 14.0 ms per step (ef3c709 against
  this, best of 3 processes), and with shared gains and mass one sum of K q - F M^-1 p + a per row
  instead of three: 14.2 -> 12.9 ms (interleaved in one process). The per-edge values are formed
  at packets only. Per-agent gains and masses agree with the previous code to 1.8e-16.
- Results: 72 lossy or saturated configurations (4x3 mesh with every mode x drops x saturation x
  noise, saved and not; a chain; per-agent masses and gains; per-agent gains; model mismatch) agree
  with the old code to 5.7e-14 of the largest value, their gradients to 2.1e-15; the delayed ones
  with the 5-row window to 1.1e-13. The NumPy peer agrees as before, now also on delayed, sampled
  and estimated links with packets (new cases in tests/test_peer.py).
- Tried, not kept:
  - what each edge holds formed slot by slot and then joined (so that a sum reads the parts): no
    difference (5.95 / 5.76 against 6.04 / 5.73 ms per step);
  - the means materialised (`_rows.materialized`) before the feedback: one evaluation 1.00-1.13 ->
    1.14-1.26 ms, slower;
  - the sum over slots as a reduction over a leading axis of size D: 3.5-3.6 ms per evaluation
    against 1.1-1.2, much slower (XLA's CPU reductions);
  - other forced materialisations against the identity dot (interleaved in one process): a
    `lax.cond` on a runtime predicate 0.90 / 1.10 against 0.99 / 1.15 ms (within the noise), a
    one-trip `while_loop` 1.14 / 1.35 ms (slower).

### Robust tuning: what held the delayed run back (2026-12-17, 22:25-23:10 UTC)

- Before: `python -m tuning.optimize --agents 64 --comm delayed --delay 0.05` stalled after 154
  steps at validation loss 0.579, in 178 s (1.15 s per step). Its line search made 376 trials, and
  each one that passed the checks cost a full gradient (about ten forward solves), refused or not.
- The Hessian of the training loss (central differences of the gradient, the 15 shared-gain
  parameters, `/tmp` script): at the paper gains two eigenvalues of 38 and 76, the rest between
  -2e-3 and 6e-2; at the stall 182 and 334 against -0.15 to 5. The two stiff ones are the
  contractivity barrier's: its own Hessian has them (38 and 76 at the start, where 1 - h = 0.016).
- Along the barrier's own descent direction its curvature fell from 47 to 7 between steps of 0.003
  and 0.03, so the barrier is not smooth there:
  - the largest sigma(w) of the frequency grid moves from one grid point to the next;
  - the tuner equalises peaks (three of height 1.14421 at 0.135, 0.486 and 1.744 rad/h at one
    iterate);
  - resonances narrower than the grid's spacing appear and vanish (the barrier was +inf at steps
    of 3e-4 to 3e-3 and finite again at 0.03).
- Tried, not kept: the barrier's peak refined by golden section between its grid neighbours, each
  pole of F_d bracketing a search of its own, and a soft maximum over the peaks (temperature 3e-3).
  It raised the paper gains' h from 0.98375 to 0.98660 and did not help. A prototype (dense BFGS
  with the barrier's Hessian exact and a secant update for the loss, and a line search on the loss
  alone) still crawled after 17-22 steps, at 0.854-0.895. The kinks where peaks meet remain, on the
  scale of the temperature.
- Kept: the line search tries candidates by their loss alone (`guarded_lbfgs(value=...)`, robust
  runs only) and takes the gradient of the accepted one. Where the gradient costs about two forward
  solves (the adaptive loss of the ideal setting) it is not used.
- Kept: the training loss runs on a 0.01 h grid (`TRAIN_DT`, `--train-dt`). Validation and the
  reported loss stay on the simulator's 0.005 h.
  - The training loss moved by 3.3e-5 (delayed 0.05 h) and 1.2e-3 (estimated 0.05 h) of itself at
    the paper gains, and by 5.5e-10 and 2.3e-8 at a tuned point.
  - 0.025 h (allowed for the estimated setting) moved it by 32 % at the paper gains (their fast
    pole against RK4's step), so it is not used.
  - Gradient 0.995 -> 0.514 s (delayed), 0.545 -> 0.256 s (estimated); forward 0.111 -> 0.062 s.
  - Then the delayed run took 200 steps in 120 s (0.58 s per step) to 0.4715, at the step limit; the
    estimated one converged after 23 steps in 19.3 s (44 s before) to 0.048136 (0.048115 before).
- Tried: two CPU devices for the batch (`XLA_FLAGS=--xla_force_host_platform_device_count=2`):
  1.01 s per step against 0.46, slower.
- The barrier's weight, delayed run, one run each:

  | weight | stopped | steps | wall s | validation loss |
  |---|---|---|---|---|
  | 0 | stalled at the hard constraint | 16 | 16.9 | 0.956 |
  | 1e-3 (the old default) | step limit | 200 | 120 | 0.4715 |
  | 1e-2 | converged | 108 | 76.4 | 0.4758 |
  | 0.018 | converged | 92 | 61.0 | 0.4679 |
  | 0.03 | converged | 80 | 60.5 | 0.4682 |

  A stronger barrier keeps the iterate away from the boundary, where the peaks meet. The losses
  of the settings differ twenty-fold (0.061 ideal, 0.082 estimated, 1.09 delayed at the paper
  gains), so a weight fixed in absolute terms is a different trade-off in each.
- Kept: the weight is 1/60 of the training loss at the start (`BARRIER_FRACTION`; `--barrier`
  still sets it outright). That is 1.01e-3 in the paper's setting (1e-3 before), 1.4e-3 estimated
  and 0.018 delayed.
- `--only tuning` afterwards (23:00 UTC, the table above):
  - ideal: 0.55 % (L-BFGS) and 0.56 % (Adam) above the optimum;
  - estimated: converged in 21.4 s (L-BFGS) and 50.3 s (Adam);
  - delayed: converged after 110 steps in 65.6 s (L-BFGS) to 0.4676, and Adam after 144 steps in
    70.2 s to 0.4489. Both are over the 60 s target.
- Where the delayed run's time goes (cProfile of the same run, 85 s under the profiler):
  - 111 gradients at 0.50-0.55 s each: 55 s;
  - 147 loss-only trials at 0.065 s: 9.6 s;
  - compilation 4.4 s;
  - 12 validations at 0.25 s;
  - 180 feasibility checks at 14 ms.
  The training loss still fell 5 % between steps 70 and 110, so the run needs its hundred steps.
  What is left is the gradient, 7.5x its forward solve.
- Since then the validation loss and c_N are one program (they were two compilations of the same
  simulation, 1.4 and 2.0 s).

### Reruns: the explicit loop, the contractivity check, the fixed-step table (2026-12-17 23:20 to 12-18 00:00 UTC)

- `contractivity_margin` of per-agent gains: the search chooses its candidates by evaluating every
  agent at the grid's first eps. When the eps it finds is that same point, that evaluation is now
  the final check too; before, a second evaluation of every agent repeated it.
  - 128x128, `--gain-spread 0.2`: 0.74 -> 0.45 s (best of 3, one process), the same margin.
  - `--only contractivity`: 0.448 s at spread 0.2 and 0.786 s at spread 0.05. At 0.05 the eps found
    is 2.1e-4, not the grid's first point, so nothing is reused.
- `--only explicit` at 23:25 UTC (the table above): compiled solve 37.9x, 30.4x and 13.1x the peer;
  whole process 4.1x, 3.2x and 3.2x. The whole-process ratios for masses and for the CW model are
  close to the 3x target.
- Why the solve is faster than in the run at 13:23 UTC (0.70 against 1.42 s with per-agent gains,
  while the peer took 26.5 against 29.4 s): not the code.
  - `fj.solve` of the 201 saves at 40bbf97 (13:27) and at this commit, alternated in separate
    processes: 0.74 / 0.73 s against 0.74 / 0.77 s.
  - So the 13:23 run was slowed by the machine. A busy core costs JAX's two threads more than the
    peer's one.
- The whole process writes out.npz, 316 MB for 201 saves at 128x128. That takes 0.83 s (cProfile);
  the peer's command writes no file.
- `--only fixed` at 23:32-00:00 UTC (the table above; the delayed-with-drops window forcing,
  60f8a65, is in it): delayed 34.2x, sampled 25.6x, estimated 23.2x, drops 13.5x, saturation
  27.1x, delayed + saturation + noise 12.7x; whole process 6.2x to 15.6x. The peer took 25-35 %
  less than at 21:07 (drops 139.8 against 214.4 s), so drops moved from 15.8x to 13.5x although
  our time fell from 13.6 to 10.3 s. Drops and the combination stay under the 20x target.
- The sampled row took 3.07 s against 2.03 s at 21:07, while every other row of ours got faster.
  The code did not change it: ef3c709 (the 21:07 run) and this commit, alternated, pinned to one
  core, 128x128 over 1 h, 0.945 and 0.944 ms per step (estimated 2.25 and 2.22).

### The tuner's feasibility check and L-BFGS's memory (2026-12-18, 00:00-00:07 UTC)

- `contractivity_margin` evaluates the 113 eps of its grid in one `eigvals` call: the matrices of
  the candidates (or of the few distinct agents) at every eps together, instead of one call per eps.
  - `check_feasible` of the paper gains (what the tuner runs for every candidate): 9.5-10.2 ->
    4.4-7.7 ms, two processes of each alternated. About 180 checks in a delayed tuning run: 1 s less.
  - The margins are the same: the test against the search over every agent holds them to equality.
  - Per-agent gains at 128x128 are unchanged (0.75-0.77 s at spread 0.05): their time is the
    evaluations of every agent.
- Tried, not kept: L-BFGS memory 20 instead of 10 (the 15 parameters' full rank), delayed run:
  107 steps to 0.4556 against 110 to 0.4676, in 80.1 against 81.8 s. Both runs took 80 s where the
  same run took 65.6 s at 23:00: the machine's speed moved by a quarter within the hour. No clear gain in
  steps.

### The delayed links' own reverse pass (2026-12-18, 00:55-02:10 UTC)

- The target it serves: the delayed tuning run within 60 s (issue 18 item 3) and the robust loss's
  gradient within 3x its forward at N = 1024 (issue 15 item 4). Before: JAX's reverse mode of the
  checkpointed scan, about 7x the forward at the tuner's size and 5.8x at 32x32.
- What it is (`formation_jax/_adjoint.py`, docs/computation.md): with delayed links, no drops, the
  exact model and no saturation or noise, the loss's closed loop is linear in the state and in the
  sent rows of the delay buffer, so RK4's discrete adjoint is written out. The forward records each
  sub-step's start and sent row. The reverse pass takes chunks of sub-steps, last first: their
  stages rebuilt together (batched over the chunk), the recursion over them one by one, the gains'
  cotangents of the chunk as one contraction. A cotangent it does not cover (the network's arrays,
  a traced delay, the peak) goes to JAX's pass. `FixedStep(adjoint="checkpoint")` keeps JAX's pass.
- Same gradient: `tests/test_adjoint.py` against `adjoint="checkpoint"` to 1e-10 of the largest
  entry (shared gains on a mesh with the delay off the grid, per-agent gains and masses with the
  CW model and the delay on the grid, an edge list), the fallback to 1e-12; 1e-13 in the tuner's
  setting. Mutation checked (the send's cotangent of the first stage dropped: the test fails).
- How it got there. The quantity: the tuner's training value and gradient (8x8, batch 4, one
  orbit, delayed 0.05 h, 1420 sub-steps), variants alternated in one process (`/tmp` A/B script
  loading two versions of the module), best of 8; the machine's speed moved by about 1.5x over
  the session, so only same-process ratios count:
  1. `jax.vjp` of each stage in a reverse scan over sub-steps, with a cotangent buffer as long as
     the history: 0.53 s against 0.35 s for JAX's pass.
  2. The stages transposed by hand (products with K^T, F^T, M^-1^T and the cost's gradient): about
     as fast as JAX's pass (0.49 against 0.51 s). The reverse scan ran 350 kernels per sub-step.
  3. What does not depend on the cotangents batched over chunks of 32 sub-steps: 0.93 s at first.
     The whole cotangent buffer was copied twice per sub-step; a ring of `slots` rows instead:
     0.47 s. The rebuilt stages' states materialised (XLA fused the stage chain into each stacked
     output and recomputed it): 0.29 s. The reads' transpose written row by row: 0.23 s (rev only).
  4. With shared gains and mass every agent's transposed stages are one linear map: the recursion
     is one (33, 18) product per sub-step (54 -> 32 kernels): 0.46 -> 0.42 s. The gains'
     cotangents of a chunk as one contraction (four thin dots took 0.3-0.9 ms each): 0.405 ->
     0.335 s. Against JAX's pass in the same process: 0.276 against 0.397 s.
  5. The chunk's length by N: at 8x8 32 sub-steps against 8, 0.245 against 0.275 s; at 32x32
     (2 h) 8 against 32, 0.185 against 0.263 s (rev only). Now about 8192 agent rows per chunk.
  6. At 32x32 over one orbit the pass was no faster than JAX's (2.12 against 2.21 s): the vmapped
     window gather padded the whole history for every chunk. One slice per chunk: 1.86 s. Every
     stage's received forcing of a chunk as one product with that slice: 1.65 s; the tuner's 0.265
     -> 0.251 s.
- Tried, not kept: a ring with 4 spare rows so that a window is one update (a select over the
  ring: 0.33 against 0.235 s); `unroll=2` in the recursion (no change); no materialisation in the
  recursion (0.31 against 0.29 s); the consumed row materialised before it is cleared, to stop XLA
  copying the ring twice per sub-step (it still does; a small scan with the same pattern does not,
  and why it does here was not found: 2 x 393 KB per sub-step at 32x32); the row taken out of the
  ring at the end of the previous sub-step instead (carried; the neighbour mean's transpose then no
  longer reads the ring): XLA still copies it twice, now before the row is cleared; elementwise sums
  of outer products (XLA turns them into the same slow thin dot).
- Where the time goes now (profile, 32x32, one orbit): per sub-step about 32 kernels in the
  recursion, the largest the (1024, 33) x (33, 18) product and the two ring copies; per chunk the
  stages' rebuild, mostly the Hill potential's Hessian along the cost's cotangent.
- `--only robust-gradient` (02:10 UTC, the table above; new section): delayed 1.74 s against JAX's
  2.17 s, 4.60x the forward against 5.75x. Earlier runs of the section during the session, before
  the last two changes: 2.12 against 2.21 s, then 2.36 against 2.19 s (an outlier: the worker
  alone, twice, right after gave 1.79 and 1.84 against 2.18 and 2.11 s). Estimated accelerations
  (JAX's pass in both columns) 3.34x. The 3x target is met by neither.
- `--only tuning`, twice (the table above is the second):
  - 01:53 UTC at 26ea83a: delayed L-BFGS 64.1 s, converged after 116 steps at 0.4686; Adam 76.2 s,
    144 steps. The ideal run took 27.4 s there against 23.1 s at 23:00 the day before (same code):
    the machine about a fifth slower.
  - 02:11 UTC at 38f68eb: delayed L-BFGS 49.0 s, converged after 95 steps at 0.4722; Adam 63.7 s,
    144 steps. The gradients of the two commits differ by round-off only; that was enough for
    L-BFGS to take another path (95 against 116 steps). The estimated L-BFGS run took 36.8 s here
    against 23.8 s at 01:53 with unchanged code: the machine's speed moved within the run.
  - Whole delayed runs, 9d5da33 (before this work) and the new code back to back: 72.5 against
    64.0 s at 01:20 UTC (the first chunked pass), 94.3 against 66.7 s at 01:40 UTC (the code of
    e2277fa).
- So the delayed tuning run is under 60 s in the last run, and over it in the one before; at the
  step counts seen (95-116) and this machine's spread it lands between about 45 and 65 s.

### The line search's accepted trial keeps its forward solve (2026-12-18, 03:34-04:20 UTC)

- Where a robust tuning run's time went (cProfile of `python -m tuning.optimize --agents 64 --comm
  delayed --delay 0.05`, 57.6 s, 95 steps): 96 value-and-gradient calls 24.4 s (0.254 s each), 118
  loss-only line-search trials 6.7 s (0.057 s each), compiling and tracing 11 s (the
  value-and-gradient program 5.5 s of it), the figure 4.7 s (two adaptive simulations 2.5 s), the
  validations 4.0 s, imports 2.9 s. 67 of the 95 steps took the full step, 28 backtracked.
- Every accepted trial ran its forward solve twice: once for its loss, once more inside the
  value-and-gradient program. `Problem` now runs the trial's forward as a jitted `jax.vjp`, which
  returns the pullback with its residuals as arrays, and keeps the last one; `value_and_grad` at the
  same point runs the reverse pass alone (a second jitted program). One tuner's gradient, 8x8 batch
  4, in one process: value 0.051 s, value and gradient 0.245 s, the forward with residuals 0.055 s,
  the reverse alone 0.166 s; the loss is the same to the bit, the gradient to 9e-19 (largest entry
  0.024). The loss-only program is no longer compiled in a robust L-BFGS run (11.0 -> 8.3 s of
  compiling and tracing, `JAX_LOG_COMPILES`).
- Whole runs, new and old code alternated: warm compilation cache 41.5 / 42.9 s against 49.8 /
  56.7 s; cold cache (`FORMATION_JAX_CACHE_DIR=off`, `--no-plot`) 55.6 / 46.4 s against 63.7 /
  54.5 s; Adam (whose every step is a value and gradient, now the two programs) 58.4 against 73.0 s.
  The same 95 steps, the same gains and history to every digit. Estimated links: 28.6 against
  28.6 s (27 steps; the saving is 27 forward solves there).
- The peak memory of the delayed runs grew (`--only tuning`: L-BFGS 465 -> 549 MB, Adam 457 -> 604
  MB): the residuals now leave one program and enter the other, where XLA could free parts of them
  as the reverse pass used them.
- The figure (`tuning.png`): the default run with and without it, cold cache, 40.2 against 34.4 s;
  alone, its first adaptive simulation 3.0-3.6 s (compilation), pyplot's import 0.7 s, the layout
  and the PNG 1.0 s. Tried, not kept: the starting gains' simulation on a thread of its own while the
  tuner works (it does not depend on the tuning): default run alternated with the code before, 35.9
  / 31.2 s against 34.0 / 33.1 s, no gain (the same PNG to the byte).
- Tried on the delayed reverse pass in the same session, in one process against the code before
  (32x32 one orbit, the reverse alone; the tuner's value and gradient):
  - kept: each stage's received forcing from its sub-step's 5 window rows, gathered from the
    chunk's slice of the history and weighted elementwise, instead of a dense product with one-hot
    weights over the whole slice (10x the flops at the tuner's chunk of 32 sub-steps): 1.303 ->
    1.256 s, 0.284 -> 0.273 s;
  - not kept: every stage's (Yq, kq, kp) of a chunk from one product with the linear map of (q, p,
    the stages' forcing) (an (18, 36) matrix per sub-step length, as the recursion's (33, 18)): 1.28
    -> 1.56 s and 0.248 -> 0.294 s; the dense product has six times the flops of the stage chain
    and runs at about 20 GFLOP/s;
  - not kept: the rebuilt stages as a `lax.scan` over the four stages (the carry materialises each
    stage's rates instead of an identity dot): 1.124 -> 1.099 s, 0.240 -> 0.243 s, within the noise;
  - not kept: kq not materialised (1.357 -> 1.456 s), or kq and kp materialised as one (N, 6) array
    (1.19 -> 1.58 s);
  - the gains' cotangents of a chunk, one thin dot of (40960, 3) by (40960, 6) rows: as einsum 0.28
    ms, blocked by 128 or 1024 rows 0.46 / 0.38 ms, transposed first 0.30 ms, as elementwise outer
    products 0.55-1.96 ms (alone, N = 1024's chunk); left as it is.

### The test suite back under 7 minutes (2026-12-18, 04:25-04:50 UTC)

- `python -m pytest --durations=0` in the repository, 258 tests, 2 workers: 566 s; 1097 s of test
  time, of which the notebooks 198 s, test_comm 144 s, test_tuning 142 s (the suite was 490-613 s in
  the last session's fresh-clone runs, over the 6 minutes the docs issue asks for).
- `--xla_backend_optimization_level=0` (LLVM's optimisations off): tests/test_comm.py and
  tests/test_adjoint.py 105 -> 80 s, the whole suite with it everywhere 438 s; but the notebook
  kernels and command subprocesses that run the longer jobs got slower (notebook 03 65 -> 85 s,
  notebook 04 23 -> 36 s, the Monte Carlo over two processes 32 -> 47 s). Kept in the pytest
  processes only: tests/conftest.py sets the flag for the backend's start and takes it out of
  `XLA_FLAGS` again, so kernels and subprocesses inherit the other two compile flags alone. The
  whole suite then 411 s. Two checks that a recorded and a plain rollout give bit-equal losses failed
  under it (1 ulp: two programs may round differently) and now allow 1e-14.
- The multi-device and multi-process tests' subprocesses replaced `XLA_FLAGS` by the device count
  and so compiled with XLA's full optimisation; they now keep the session's compile flags: the four
  tests 90 -> 77 s (one run each).
- Tried, not kept: the flag also in the kernels of notebooks 01 and 02 and in the command-line
  subprocesses (all but notebooks 03 and 04 and the runs over several processes): 518 s in one run,
  with tests that run in the pytest processes either way 20-30 % slower than in the run before (the
  machine); inconclusive, and more to maintain.
- Fresh-clone `bash .ci/run`: 451.7 s at 1826b07, 402.5 s at 090dde1 (258 tests, rc 0).

### Benchmarks after these changes (2026-12-18, 04:52-05:08 UTC, at 24a39f5)

- The tuning section now times the users' command itself, with its figure (it ran `--no-plot`).
- The machine was in a slow spell: the ideal L-BFGS run, whose code did not change, took 23.7 s at
  03:58 UTC (d4adf96), 29.0 s at 04:54 and 32.1 s at 05:02.
- `--only robust-gradient`, twice: delayed 5.37x the forward (2.05 s; JAX's pass 2.15 s, 5.63x), then
  5.61x (2.44 s; JAX's 2.59 s); estimated (JAX's pass) 4.70x, then 3.56x (its forward 0.415 and
  0.598 s). Against 4.60x and 3.34x at 02:10 UTC: the forward and the gradient move differently with
  the machine, so one run's ratio moves by a fifth. The 3x target is not met.
- `--only tuning`, twice (the table above is the first): delayed L-BFGS 65.4 s, then 67.5 s, both
  104 steps to 0.474377 (95 steps to 0.472192 before the window gather above: the gradients' round-off
  changed L-BFGS's path); estimated L-BFGS 25.9, then 35.2 s; delayed Adam 81.2, then 73.9 s. In
  both runs the delayed L-BFGS run took 2.1x the ideal one (51.2 / 23.7 s at 03:58 UTC, the same
  ratio), so it is within 60 s when the ideal run takes under about 28 s, as in this machine's
  faster hours; not in this spell.

### Drops with ideal links on the agents' errors; noise by Box-Muller (2026-12-18, 06:10-07:15 UTC)

- Ideal links with drops solved the masked acceleration loop (255 sequential wavefronts at 128x128)
  at every evaluation: 4 + 1 per packet per step. Between two packets the edges that are up and what
  the others hold are fixed; with the controller's model equal to the plant, exact measurements and
  no saturation, each agent's error against what it holds of its neighbours then evolves on its own
  (docs/computation.md), and RK4 commutes with that fixed affine map. `rollout` now steps the errors
  (`Ideal.error_step`; with shared gains and mass one linear map per sub-step, RK4's polynomials in
  hA formed once) and maps back by one masked solve per sub-step; at a packet one solve of width 3n
  gives the positions, momenta and accelerations the edges then hold. The errors are carried between
  packets (recomputed from the states only after a packet).
- 128x128, 0.3 h, 21 saves, ms per step, the old and new programs in one process (best of 5-8, the
  machine's spells moved both by 1.5x between runs): 3.95 / 5.57 / 5.39 -> 2.26 / 2.76 / 2.96 (first
  version, then with the packet's solve merged, then with the errors carried; A/B of the last two
  against each other 3.10 / 3.31 against 2.96 / 3.38 ms, best / median). Stepping the errors with
  RK4's four evaluations instead of the linear map: 4.12 against 3.47 ms per step; pieces alone at
  N = 16384: the error map 0.33 ms, the linear-map step 0.32, the masked solve of width 6 0.60-0.92,
  a packet's solve with what the edges hold 1.17, the held sums 0.44.
- `--worker fixed-jax 128x128 drops`, alternated with the code before, two cold processes each
  (2400 steps): 9.12 / 7.86 s against 17.09 / 16.15 s (a slow spell; the last table had 10.33 s);
  the peer 169.1 s in the same spell.
- The same numbers: the trajectories of a 128x128 run agree with the old path to 3.0e-15 (q),
  1.3e-12 (p) and 6.9e-14 (u) of their largest values; the final positions of the full orbit to
  1e-15. Tests: the error map, its rates, the sub-step and the packet's solve against the states'
  loop (`test_lossy_ideal_links_errors_map_the_states_and_their_rates`: a mesh, per-agent gains and
  masses, a chain) and whole runs against the states' stepping (1e-12). Mutation checked (the
  leader's forcing at the wrong stage time, the held accelerations added twice: both fail).
- Not covered: runs without saves (`FixedStep`, the tuner's loss), whose running cost needs the
  agents' states at every stage, still step the states.
- Measurement noise: `jax.random.normal` in float64 (its inverse error function) cost 3.3 ms per
  draw of (16384, 6); the uniforms alone 0.8 ms, their Box-Muller transform 2.1 ms, a float32 normal
  2.0-2.4 ms (alone). In a run (delayed + noise, 128x128, one process): 4.70 ms per step with the
  normal draw, 2.90 with Box-Muller, 2.50 with bare uniforms, 2.24 with no draw at all. Kept:
  Box-Muller from the same stream of uniforms (`Sensor.draw`, docs/model.md; the noise numbers
  change). Delayed + saturation + noise: 4.1-4.5 -> 3.0 ms per step, in one process. Tried: the same
  transform written with `log1p(-u)` and the deviations multiplied in before cos and sin, the same
  numbers to 1.7e-19, 4.3 ms per step (slower than the normal draw). Test: every column of a draw,
  and one agent over 400 packets, passes Kolmogorov-Smirnov against the normal; q and p errors are
  uncorrelated (mutation checked: a wrong radius, a shared uniform).
- `--worker fixed-jax` for the combination, alternated (best of 2 per process): 11.75 / 7.88 s
  against 9.76 / 10.27 s; the peer 159.3 s.
- `simulate`'s fixed-step program now returns only the saved trajectory, so XLA drops the run's
  peak and final errors that simulate never reads (every agent's error norm at every step).
- Where the combination's time goes now (128x128, one process, ms per step): 3.94 with the
  Box-Muller draw, 2.45 with a trivial draw, 2.57 with the noise never redrawn (the packet's `cond`
  then does nothing): the draw is still about a third of the run. Its uniforms cost 1.5-1.7 ms per
  (2, 16384, 3) draw under XLA's elemental emitters (0.8-0.9 ms under the default emitters, which the
  fixed-step commands do not use), linear in the count; `rbg` keys draw them in 0.8-0.9 ms but their
  bits are not guaranteed across JAX versions and backends, so not taken; two uniforms from one
  64-bit draw would halve it at a resolution of 2^-32 (a tail cut at 6.7 sigma); not taken either.
- The rest of the combination's extra cost (profile, 128x128, 60 steps, a trivial draw in place of
  the noise): its kernels sum to 267 ms against 161 ms for delayed + saturation alone. The stages'
  fusion 43 against 23 ms (measured and true states differ, so both are formed), the delay buffer's
  row write 34 against 19 ms, the packet's `cond` 17 ms, copies inside the stage loop 10 + 9 against
  3 + 3 ms. Not worked on.
- The test suite: `python -m pytest --durations=40` in the repository 403.1 s (263 tests); with
  `-n 3` on the 2 cores 437.7 s (not kept). Fresh-clone `bash .ci/run` at 2c8da31: 263 passed in
  436.6 s, rc 0; at 1c73694 (docstrings and text since) 381.8 s, rc 0. The longest items: notebook
  02 86 s (its sweep 30 s, the two continuum studies 16 + 13 s, the operator residuals 8 s),
  notebook 03 61 s, the two-process Monte Carlo 29 s.

### Noise from one 64-bit word; XLA's own dots for the fixed-step commands (2026-12-18, 08:41-10:10 UTC)

- The noise draw, alone under the commands' flags (N = 16384, n = 3, best of 20): 32-bit words are
  no cheaper than 64-bit ones (2 x (N, n) uint32 0.83 ms, (N, n) uint64 0.55 ms): JAX's threefry
  gives a 64-bit word per counter, the same work. On CPU it runs as a rolled `while` loop (0.59 ms
  per draw in a profile of the run); the float64 transform (log, sqrt, cos, sin) took 0.96 ms more.
- Variants of `Sensor.draw` in one process, delayed 0.05 h + umax 3 + noise 0.001, 128x128, 0.3 h,
  ms per step (best of 8): two float64 uniforms (before) 2.916; one uint64 word, its high 40 bits
  the radius and its low 24 the angle, float64 transform 2.514; the same with the angle, cos and
  sin in float32 2.259; a trivial draw 1.690. Also tried: two 32-bit words (3.065 against 3.087),
  the float32 transform of two 32-bit words (2.786 against 2.889), cos and sqrt(1 - cos^2) instead
  of cos and sin (2.936 against 2.889).
- Kept: one 64-bit word, the angle in single precision. The radius is cut at 7.54 (beyond it the
  normal pair has probability 2^-41); the single-precision angle moves a sample by at most about
  3e-7 of its radius. The noise numbers change. The test now also checks the draw against the
  formula of docs/model.md applied to the packet's words in NumPy. Mutation checked: the radius's
  40 bits scaled by 2^-32, or an angle of 23 bits, fails it.
- `--worker fixed-jax 128x128 "delayed + saturation + noise"`, the code before and after
  alternated: 7.51 / 7.63 s against 5.94 / 5.82 s.
- `--only fixed` at 08:51 UTC (the noise change only): delayed 24.7x, sampled 56.4x, estimated
  19.0x, drops 27.6x, saturation 24.0x, the combination 20.0x (6.65 s against 133.3 s); whole
  process 7.7x to 18.0x.
- Then a profile of the estimated links (128x128, 60 steps): the 4 identity dots per step that keep
  the neighbour mean's argument in a buffer of its own (`formation_jax._rows.materialized`) ran as
  YNNPACK fusions at about 105 us each, a quarter of the step. Alone at (16384, 3): such a dot took
  365 us, and 109 us as XLA's own dot (`--xla_cpu_experimental_ynn_fusion_type=`, empty); a copy
  77 us. In front of a consumer that reads rows shifted, 1301 against 690 us (1.5 ms unmaterialised).
  Tried as barriers instead of the dot: a `while_loop` and a `cond` on a data-dependent predicate.
  XLA fused through both (the unmaterialised time).
- The flag, in separate processes alternated (128x128, 0.3 h, ms per step, two runs each):
  estimated 1.356 / 1.409 -> 1.063 / 1.119; saturation 2.682 / 2.707 -> 2.125 / 2.463; delayed
  0.847 / 0.874 -> 0.840 / 0.849; drops 1.223 / 1.316 -> 1.230 / 1.443; the combination
  1.766 / 1.843 -> 1.743 / 1.974.
  - The robust gradient at 32x32, one orbit: delayed value and gradient 1.72 -> 1.51 s (4.74x ->
    4.05x its forward); estimated forward 0.516 -> 0.387 s and value and gradient 1.92 -> 1.83 s
    (3.72x -> 4.74x: the forward gained more).
  - `python -m tuning.optimize --agents 64 --comm delayed --delay 0.05`, cold cache, alternated:
    67.4 / 52.3 s without, 59.6 / 44.6 s with (104 and 108 steps: the gradients' round-off moved
    L-BFGS's path).
  - The paper's adaptive solve (128x128, 201 saves) is slower with it: 0.67-0.90 -> 0.81-1.15 s.
  - The test session (tests/conftest.py's flags): tests/test_comm.py and tests/test_adjoint.py
    67 s without, 70 s with. Not added there.
- Kept: `formation_jax.cli.use_elemental_codegen` sets it next to the elemental emitters' flag, for
  the commands that run only fixed-step programs (docs/computation.md). A value already in
  `XLA_FLAGS` is kept.
- `--only fixed` at 09:32 UTC (the table above): every row at or above 20x: delayed 27.8x, sampled
  60.5x, estimated 28.8x, drops 21.4x, saturation 30.9x, the combination 26.0x; whole process 7.8x
  to 13.6x. The drops row's 8.56 s was a slow moment. The same program alternated with the code
  before the flag right after: 4.38 / 3.81 s against 4.25 / 4.89 s.
- `--only robust-gradient` at 10:00 UTC: delayed 3.70x its forward (1.60 s; JAX's pass 6.33x),
  estimated 4.93x (JAX's pass in both columns, 4.76x). The 3x target is not met.
- `--only tuning` at 10:02 UTC: delayed L-BFGS 53.7 s (108 steps), Adam 67.5 s; estimated 21.6 /
  43.8 s; ideal 25.0 / 27.6 s (0.55 % and 0.56 % above the optimum).
- Where the delayed reverse pass goes now (profile, 32x32, one orbit, the reverse alone 0.96 s):
  per sub-step about 130 us (the recursion's (1024, 33) x (33, 18) product 41 us, two copies of
  the cotangent ring 15 us each, its six row updates 6 us each); per chunk of 8 sub-steps about
  2 ms (the rebuilt stages' sources 0.53 ms, the gains' contraction 0.2 ms plus 0.27 ms to lay out
  its two operands).
- Then the same two flags for `simulate`'s runs without the closed form (per-agent gains or
  masses, a plant that is not the model; decided from the flags before JAX starts). Whole
  processes at 128x128, 201 saves, cold cache, alternated, two each: per-agent masses 9.24 / 7.54 s
  without, 7.19 / 6.91 s with; the CW model on the nonlinear truth 11.03 / 8.45 s without, 8.17 /
  7.05 s with. `fj.simulate` in one process, first call / best later call: per-agent gains 3.88-4.00
  / 1.38-1.54 s without, 3.18-3.45 / 1.36-1.40 s with; masses 3.76-4.08 / 1.64-1.94 s without,
  3.23-3.25 / 1.50-1.57 s with; CW 4.96-5.92 / 2.70-2.80 s without, 4.20-4.31 / 2.21-2.37 s with;
  the final positions the same to 12 digits. Kept; the explicit benchmark's worker sets them too.
- `--only explicit` at 10:28 UTC (the table above), in a slow spell (the peer 25.4-32.9 s against
  22.2-26.5 s at 23:25 yesterday): the compiled solve 51.5x, 22.9x and 11.8x the peer; the whole
  process 4.4x, 3.9x and 3.3x (4.1x, 3.2x and 3.2x before).
- Tried on the delayed reverse pass afterwards, not kept (32x32, one orbit, the tuner's flags, old
  and new in one process, value and gradient best of 6):
  - the gains' contraction of a chunk as three dots without the concatenations of its operands:
    1.513 against 1.449 s;
  - the ring's row materialised before it is cleared: XLA still copies the ring twice per
    sub-step, although in the HLO the only reader of the ring parameter is then the row's own
    fusion (1.656 against 1.628 s);
  - chunks of 4 or 16 sub-steps instead of 8: 1.455 and 1.477 against 1.463 s.
- `python -m tuning.optimize --agents 64 --gains-kind per_agent --steps 10 --no-plot` (ideal setting,
  the explicit loop) with the two flags: 48.4 against 51.6 s, one run each; not taken.
- The default sweep with both flags, `FORMATION_JAX_CACHE_DIR=off python -m formation_jax.scalability
  --out DIR` (10:45 UTC): 89.6 s whole process (the target is 2 minutes; 96-97 s with the elemental
  emitters alone). Its c_N agree with docs/scalability.csv (written at 2bd165d) to 1e-12 in every
  row but the delayed ones, which moved by up to 1.5 % (N = 16) with the changes to the delayed links
  since (their fourth-order reads among them); docs/scalability.csv, the figure and the guide's table
  are this run's now.

### Estimated accelerations' own reverse pass (2026-12-18, 11:15-13:10 UTC)

- The target it serves: the robust loss's gradient within 3x its forward at N = 1024 (issue 15
  item 4). Before: JAX's pass, 4.76-4.93x with estimated accelerations.
- What it is (`formation_jax/_adjoint_estimated.py`, docs/computation.md): with shared gains and
  mass, no drops, noise or saturation and the exact model, the loop is linear in (q, p, w); RK4's
  discrete adjoint is written out as for delayed links, without the delay buffer: the forward
  records each sub-step's start and filter state, the stages of a chunk of sub-steps are rebuilt at
  once (batched), the transposed stages run sub-step by sub-step, and a chunk's gains' cotangents
  are two products. `_adjoint.fixed_step` (the custom VJP) now takes the pass as an argument.
- How it got there (32x32, one orbit, 2368 sub-steps; value and gradient with respect to K;
  variants of the module alternated in one process after `jax.clear_caches()`, best of 4-8; the
  forward took 0.41-0.67 s in these runs, so ratios are within one process only):
  1. JAX's reverse mode of one sub-step, vmapped over chunks of 8 (the sources and the gains'
     cotangents), with a sequential recursion: 3.42 s against JAX's whole pass 2.06 s. XLA fused
     the unrolled stages and the neighbour mean's shifts into fusions of 250-430 HLO lines (1.2-1.4
     ms each per chunk for (8, 1024, 3) arrays).
  2. Everything by hand, with the recursion in the network's structure: the step matrix is
     A(h) = sum_j L^j (x) B_j(h) (I (x) J_0 and L (x) J_1 multiply as powers of L), so the
     sequential part is one (1024, 9) x (9, 45) product and four transposed neighbour means per
     sub-step; the running cost's part and the gains' cotangents from batched stage chains. 4.4 s
     at first; the transposed stages' results materialised: 2.2 s; 4.4-4.5x the forward, against
     4.8x for JAX's pass. The batched chains (two per chunk, 8 transposed stages) cost more than
     the recursion saved.
  3. The transposed stages sub-step by sub-step instead (as for delayed links), only the rebuild
     batched: 3.6x. Ablations (one process): the rebuild 1.16 s of 2.27 (the feedforward at every
     stage 0.49, the drift's vector-Jacobian product 0.37, the neighbour mean 0.31), the recursion
     0.55, the gains' contraction 0.32.
  4. The contraction as two products instead of one of concatenated operands (their copy was
     most of it): 3.36 -> 2.83x in one run (4.3 -> 4.1x in others). The first transposed product
     of each stage not materialised: 3-5 % faster (kept).
  5. Then `--worker robust-grad 32x32 estimated` twice, alternated with JAX's pass: 1.48 / 1.39 s
     against 1.85 / 1.90 s, forward 0.41 / 0.42 s: 3.60x / 3.30x against 4.49x / 4.51x.
- Tried, not kept:
  - every stage's q, p and u - u_ff recorded by the forward pass instead of rebuilt (the stages'
    rebuild then a few products): the record is 4x larger and its writing cost the forward
    0.42 s (0.51 -> 0.93 s; one array of (2368, 4, 1024, 3) about 0.1 s), so 1.67 / 1.84 s against
    JAX's 1.93 / 2.83 s, no faster than the rebuild, with twice the peak memory (981 MB);
  - the recursion as Horner's scheme of the Taylor polynomial, lambda + h J^T (lambda + h/2 J^T
    (...)), with the coupling through L^T on the n momentum columns only: 93-143 us per sub-step
    alone against 107 us for the B_j form;
  - chunks of 4, 16 or 32 sub-steps instead of 8 (16: 10 % faster in one run, no faster in the
    next; three more runs at the end, 8 against 16: 1.376 / 1.500 / 1.417 against 1.435 / 1.486 /
    1.658 s); the feedforward evaluated once per distinct stage time of a chunk (no gain in one run);
  - fewer materialisations in the rebuild (kq and beta: 5.0x against 3.75x).
- Same gradient: tests/test_adjoint.py against `adjoint="checkpoint"` to 1e-10 of the largest entry
  on the 4x3 mesh (default suite) and the edge list (slow); 2e-13 at 32x32. Mutations checked: the
  filter's initial state's cotangent dropped from p0's, the send's cotangent dropped from q's, the
  drift's velocity cotangent dropped: each fails the test. Which runs each pass serves is tested too
  (the shared-mass or the exact-model condition dropped: that test fails).
- `--only robust-gradient` twice (12:29 and 12:36 UTC): delayed
  4.50x and 4.93x (2.02 and 2.18 s; 1.60 s, 3.70x at 10:00 with the same pass), estimated 3.97x
  and 4.34x (1.78 and 2.05 s) against JAX's 5.16x and 4.59x. A slow spell: the delayed pass of
  cdac244 (before this change) and of this commit alternated right after, twice each, 1.54 / 1.77 s
  and 1.42 / 1.98 s, the same. So with estimated accelerations the gradient is now 3.3-4.3x its
  forward in today's runs (4.8-4.9x before), delayed 3.7-4.9x; the 3x target is met by neither.
- `--only tuning` at 12:30 UTC, in the same slow spell (the ideal runs, whose code did not change,
  took 40.0 / 42.4 s against 25.0 / 27.6 s at 10:02): estimated L-BFGS 25.8 s (27 steps), Adam
  52.3 s; delayed L-BFGS 72.0 s, Adam 84.8 s. Again at 12:50 UTC: ideal 28.1 / 32.9 s, estimated
  25.2 / 53.1 s, delayed 63.1 / 76.6 s. Neither put in the tables above (the 10:02 run stays).
- At the tuner's size (8x8, a batch of 4, one orbit; value and gradient of the batch's mean loss,
  `adjoint="auto"` against `"checkpoint"` in one process, best of 6): 0.453 against 0.564 s, the
  forward 0.116 s. Chunks of 16 or 32 sub-steps there instead of 64: 0.566 and 0.473 against 0.435 s.
  Whole runs of `python -m tuning.optimize --agents 64 --comm estimated --filter-tau 0.05 --no-plot`
  (cold cache), cdac244 and this commit alternated: 26.5 / 21.8 s against 24.4 / 20.7 s (27 steps
  each, the same losses); most of such a run is compiling and the line search's forward solves.
- `--only robust-gradient` once more at 13:00 UTC (the table above): delayed 4.25x (1.65 s; JAX's
  6.79x), estimated 3.85x (1.94 s, its forward 0.50 s; JAX's 4.14x).
- Also measured, the test suite with three workers instead of two on the 2 cores (`python -m pytest
  -n 3`): 556 s against 381-450 s; not taken.
- Fresh-clone `bash .ci/run`: 268 passed in 490.9 s at 2f0841d and 492.5 s at 321ecce (rc 0; 8 m 25 s
  with the install, 15 m 26 s of CPU against 13 m 14 s for 266 tests this morning). The two new
  default tests take about 11 s of it; the rest is the machine's afternoon (the same programs ran
  10-60 % slower in the benchmarks above). Over the 6 minutes.

### Tuning under 60 s, per-agent gains files, the sweep with drops, the suite (2026-12-18, 13:41-14:45 UTC)

- `--only tuning` at 13:56 UTC (the table above): every run within 60 s. Ideal L-BFGS 23.0 s (0.55 %
  above the optimum), Adam 28.6 s; estimated 19.7 / 34.7 s; delayed L-BFGS 44.0 s (108 steps, to
  0.468482), Adam 49.2 s (144 steps, to 0.448931). Before it, at 13:50, `python -m tuning.optimize
  --agents 64 --comm delayed --delay 0.05 --no-plot` (cold cache) took 42.0 s, 158 % CPU.
  - The same commands ran 63-72 s (delayed) and 28-40 s (ideal) in the slow spells of 12:30 and
    12:50 UTC: the machine, not the code (the ideal run's code did not change).
  - Where such a run's time goes (`cProfile` of a 3-step run, and its `Problem` timed alone at 8x8,
    a batch of 4): about 10 s before the first step (imports 2 s, tracing 6 s, XLA 5 s, partly at
    once); then per step a forward solve of 0.061 s, its reverse pass 0.134 s (2.2x the forward),
    the barrier 2.4 ms, the validation program 0.178 s every 10 steps.
- The default `python -m formation_jax.scalability` (both graphs, 16 to 10000 agents, 4 modes): 72.4 s
  whole process at 14:27 UTC (target 2 minutes).
- The robust gradient's cores (32x32, one orbit, `time.process_time` against the wall clock): the
  forward uses 1.3 cores, the value and gradient 1.55-1.64 (delayed and estimated). XLA's CPU runtime
  already runs some of the pass's independent kernels at once.
  - Tried, not kept: the estimated pass software-pipelined, each chunk's stages rebuilt in the
    iteration before its recursion (carried), so that the next chunk's rebuild and this chunk's
    recursion are independent. XLA did not overlap them: 1.507 against 1.338 s in one process (the
    same gradient), 1.61 against 1.55 cores.
- gains.json of per-agent gains: `--gains` (simulate, Monte Carlo, sweep) and the tuner's `--start`
  ran the file's agent mean without a word. They now run the per-agent gains (`fj.load_gains`), and
  refuse a file of another size in one line. Tested against `--gain-spread 0.2` (the same
  trajectory bit for bit from the file of its gains; the mean's differs).
- The sweep with drops (`FixedStep(cost=False)`: the sweep reads the peak and final errors only, so
  with ideal links and drops its runs step the agents' errors, one loop solve per sub-step instead
  of one per evaluation):
  - 64x64, 10 % drops, one orbit, compiled: 5.17 -> 2.03 s; peak, c_N and final errors the same to
    1e-13. Delayed links with 20 % drops: 5.99 -> 5.13 s (the cost left out; the same numbers bit for
    bit).
  - `python -m formation_jax.scalability --sizes 4096,16384 --graphs mesh --modes ideal --drop-prob
    0.1`, whole process, the commit before and this one alternated: 17.7 / 23.8 s against 10.1 /
    13.3 s.
  - The default sweep with drops, `python -m formation_jax.scalability --drop-prob 0.1` (both graphs,
    16 to 10000 agents, 4 modes), whole process: 213.4 s at f208516 against 105.1 s at this change
    (15:17-15:25 UTC, one run each); its 48 rows' c_N agree to 1e-12. The ideal rows at 10000 agents
    13.8 -> 3.5 s.
  - The tuner's loss with drops still steps the states: its running cost needs them at every stage.
- The test suite: `python -m pytest` took 381.0 s at 13:43 UTC (268 tests; 12 m 29 s of CPU). The
  command-line subprocesses of the tests now compile with LLVM's optimisations off like the pytest
  processes (only the notebook kernels keep them): six subprocess tests 75.7 / 83.2 -> 69.0 /
  70.8 s (alternated, serial), the notebooks 03 and 04 37.2 and 12.5 s with the optimisations and
  49.5 and 23.3 s without. Then 271 tests in 357.2 s at 14:21 UTC (11 m 41 s of CPU).
- Where the estimated pass's time goes (32x32, one orbit, module variants alternated in one process,
  `/tmp` script; the numbers of the variants that drop a part are wrong, only their times count):
  the whole value and gradient 1.91 s against a forward of 0.42 s; without the reverse pass (the
  forward that records, alone) 0.42 s; without the recursion (the rebuild and the gains'
  contraction alone) 1.70 s. In a second run (forward 0.37 s, that variant 1.18 s), dropping one
  part of it at a time: the drift's vector-Jacobian product -0.21 s, the feedforward -0.13 s, the
  gains' contraction -0.30 s; without the materialisations 2.48 s. So the recursion is the small
  part (about 0.2 s); the rebuild of the stages (about 0.5 s) and the contraction are what the
  pass costs beyond its forward.
  - The contraction is two products (C 4 N, 3)^T (C 4 N, 6) per chunk, memory- and shape-bound:
    alone (32768 rows) 196-232 us for XLA's dot, 203 us for NumPy's, 166-195 us as a batch of
    blocks, 230 us with both operands transposed first; not worth a change.
  - Tried, not kept: the contraction as elementwise products summed per agent ((N, n, 2n)
    accumulated over the run, summed over agents at the end): 2.51 against 1.99 s.
  - A dot with both operands contiguous along the contracted rows (`dot_general` of two (n, K)
    arrays) inside the pass: at 32x32 the variant had not finished after 15 minutes (9 GB resident);
    at 8x8 it compiled and gave the same gradient but a timing loop of 4 calls did not end within
    2 minutes. Not pursued.
- Tried, not kept: the drift's transpose along beta in the estimated rebuild as forward mode (its
  q-Jacobian -grad^2 U is symmetric, so a `jax.jvp` gives it; the v part by its linear transpose)
  instead of `jax.vjp`: 1.965 against 1.971 s, the same gradient to 4e-14.
- The delayed pass's ring of cotangent rows in the recursion's carry (32x32): without its updates
  (a wrong gradient, timing only) 1.82 s against 2.18 s, 1.94 s with the stages' forcing
  cotangents still computed and output. Moving the ring's updates out of the recursion (possible
  where a chunk is shorter than the delay's smallest lag) would save at most about 10 %; not done.
- Per-agent gains at the tuner's size (8x8, a batch of 4, training step 0.01 h; value and gradient
  against the forward, best of 5): estimated accelerations 0.468 / 0.105 s (4.45x, JAX's pass)
  against shared gains 0.204 / 0.051 s (3.98x, the hand-written pass); delayed links 0.364 / 0.064
  s (5.67x) against 0.218 / 0.049 s (4.41x), both by the hand-written pass.

### The robust gradient's reverse passes, profiled (2026-12-18, 15:54-17:30 UTC)

- How: XLA's per-kernel trace (`XLA_FLAGS=--xla_cpu_enable_xprof_traceme=true`, `jax.profiler.trace`
  with a Perfetto trace, summed per kernel; the trace's own cost inflates the many small kernels),
  and variants of each pass's module alternated in one process against the same recorded forward
  (32x32, one orbit; the reverse pass alone, best of 6). The forward that records costs 1.2-1.3x the
  forward (0.43 against 0.35 s): it writes 175-190 MB of fresh buffers per call, 42,600 page faults
  (0.09-0.14 s of system time against 0.03). `MALLOC_MMAP_MAX_=0` cut the faults to 14,000 and made
  it no faster.
- Kept, estimated accelerations (reverse pass 1.01 -> 0.89-0.92 s):
  - delta = xi - alpha materialised once per transposed stage, read by both products (K^T delta and
    F^T delta), where each column of them recomputed the transposed neighbour mean: 1.008 / 1.022
    -> 0.956 / 0.972 s;
  - the gains' cotangents as one product of delta against the stages' (q, v), with x_K = c - q and
    x_F = v - 1_leaders qdot_r: the leaders' rows summed against their reference per stage and alpha
    summed over the run against the constant offsets at the end (half the rows read): 0.956 ->
    0.943 s; the gradient the same to 2e-13 (dropping either new term fails tests/test_adjoint.py);
  - chunks of 16 sub-steps at 32x32 instead of 8 (`CHUNK_ROWS` 16384): 0.946 / 0.962 -> 0.886 /
    0.919 s; 2: 1.168, 4: 1.036, 32: 0.948 s. The tuner's 8x8 keeps its 64.
- Kept, delayed links (reverse pass 1.14 -> 1.00-1.03 s): row k's slot of the ring of cotangent rows
  cleared after the stages' reads are added, not before. Before, rho_k's readers kept the old ring
  alive past the update and XLA copied the whole ring (16 x 1024 x 3) twice per sub-step (the
  trace's `copy` kernels, 35 us per sub-step): 1.136 / 1.147 -> 1.033 / 1.058 s. And (F + G + R)^T as
  one product in the rebuild: 1.023 -> 0.996 s.
- Tried, not kept:
  - delayed: each chunk's window rows gathered straight from the recorded sent rows (no (steps, N, n)
    history built): 1.141 against 1.033 s; the history as one gather: 1.020 against 1.017 s; chunks
    that divide the sub-steps (no padding): 1.015 against 1.017 s; the Hessian-vector product
    materialised: 1.067 against 1.023 s;
  - estimated: the recursion's scan unrolled by 2 (0.902 against 0.919 s) or fully (0.947 against
    0.946 s);
  - forward mode over K's 9 entries (`jax.jacfwd` of the checkpointed loss): 9.4x the forward
    (3.32 s), against 3.9x for the reverse pass;
  - the stages' arrays transposed to (n, N) (contiguous per coordinate): in a micro-benchmark of a
    stage's products 86 against 50 us per step; not pursued.
- At the tuner's mesh (8x8, one state; reverse pass alone): estimated 0.0819 -> 0.0772 s, delayed
  0.1052 -> 0.0999 s.
- `--only robust-gradient` at 16:18 and 16:20 UTC (the table above): delayed 4.43x / 4.45x (1.458 /
  1.449 s; at 12:59, 1.653 s but 4.25x, the forward then 0.389 s against 0.325 s now), estimated
  3.73x / 3.61x (1.365 / 1.268 s). The 3x target was still not met then: the recording forward
  costs 1.2-1.3x the forward, and the rebuilt stages and their transposes each took more than a
  forward's work (the next items found why).
- Then (16:25-16:50 UTC), the same method with every gain traced (as the tuner's theta makes them;
  with K alone traced and Jbar, Rbar constants XLA fuses differently, and a forward variant that
  was 15 % faster that way was no faster with all traced):
  - Ablations of the estimated pass (a part dropped, its numbers wrong, timing only): 0.90 s whole,
    0.52 s without the recursion, 0.42 s without the rebuild, 0.84 s without the gains'
    contraction. So the recursion was 0.38 s, more than a forward step per sub-step: its fusions
    recomputed their fused producers for every element they read.
  - Kept, estimated: e = (delta + alpha + kappa_w) / tau materialised (0.908 -> 0.831 s), then mq
    (-> 0.790 s; materialising mq alone had been 3-5 % slower), then in the rebuild the leader's
    state materialised (-> 0.746 s from 0.936 s in that run) and given to the feedforward
    (`Network.feedforward(t, leader)`, -> 0.653 s): fused, the reference's nested jvp (its sines)
    was evaluated again for every element of every consumer. 0.94 -> 0.65 s in all.
  - Kept, delayed: the same leader's state in its rebuild, 0.999 -> 0.954 s; chunks of 16 sub-steps
    at 32x32 (`CHUNK_ROWS` 16384): 1.006 / 0.979 -> 0.949 / 0.941 s (32: 0.961 s). Its ablations:
    1.00 s whole, 0.60 without the recursion (0.40 s, the (1024, 33) x (33, 18) product per
    sub-step 50 us of it), 0.62 without the rebuild, 0.84 without the gains' contraction.
  - Tried, not kept (delayed): the gains' contraction as three products without concatenated
    operands (1.004 against 1.012 s; with the stages stacked per agent, 1.023 against 0.997 s); the
    sources' part of the per-sub-step product batched over the chunk (1.050 against 0.966 s); the
    sources or the Hessian-vector product materialised (0.953-0.997 against 0.936 s); the
    recursion unrolled by 2 (0.977 against 0.976 s); the per-agent recursion for shared gains
    (1.043 against 0.928 s).
  - The forward's cost rate now passes the leader's state to the feedforward too: the forward's
    time is unchanged in every setting at 8x8 and 32x32 (XLA had merged the two evaluations there).
- At the tuner's size (8x8, a batch of 4, training step 0.01 h, every gain traced; value and gradient
  of the batch's mean loss, the pass of 8a7994b against this one alternated, best of 6): delayed
  0.256 -> 0.228 s (5.07x -> 4.51x the forward's 0.0505 s), estimated 0.2065 -> 0.1775 s (4.05x ->
  3.48x).
- `--only robust-gradient` at 16:40, 16:44 and 16:55 UTC: estimated 2.91x, 2.88x, 2.85x (1.027, 1.042,
  1.009 s; JAX's pass 4.8-4.9x): within the 3x target. Delayed 4.16x, 4.09x, 4.04x (1.375, 1.406, 1.378
  s): not. Its recording forward costs 1.3x the forward and its reverse pass 2.8x.
- `--only tuning` at 16:49 UTC (the table above): ideal 20.4 / 24.4 s, estimated 17.5 / 33.3 s,
  delayed 42.7 / 56.4 s (L-BFGS / Adam), all converged. The delayed L-BFGS run takes 98 steps to
  0.471757 (108 to 0.468482 before: the gradient's round-off changed its path). The delayed Adam
  run alone right after (`/usr/bin/time`, cold cache): 49.6 s.
- Then the delayed pass once more (17:00-17:15 UTC, all gains traced, alternated in one process):
  - kept: the stages' sources returned apart by the rebuild and joined by the recursion's
    concatenation per sub-step (joined in the rebuild, all 4 stages' sources were one fusion of 364
    lines): 0.940 / 0.977 -> 0.934 / 0.920 s;
  - kept: the history of sent rows as one gather of the sending sub-steps' rows (every step sends
    once, from its first sub-step) instead of a broadcast history and a scatter into it: 0.885 /
    0.907 -> 0.808 s (with chunks of 8 and the sources joined, at 16:05, it had been no faster);
  - tried, not kept: chunks of a size that divides the sub-steps (14 for 2604, no padding copy):
    0.844 alone, 0.802 against 0.808 s with the gather; the gains' contraction's operands from the
    stages' arrays left apart: 0.845 against 0.851 s; the stages' forcing cotangents materialised
    before the ring's 5 row updates (0.926 against 0.847 s), or the 5 rows formed at once (1.018 s).
  - The delayed pass now: reverse 0.85 s, the recording forward 0.44 s against a forward of 0.33 s
    (1.3x; what it writes, 190 MB a call, is most of the difference). The per-sub-step
    (1024, 33) x (33, 18) product is 50 us of the recursion's 150 us per sub-step.
- `--only robust-gradient` at 17:09 and 17:13 UTC (the table above is the second): delayed 3.75x /
  3.87x (1.265 / 1.311 s), estimated 2.80x / 2.85x (0.998 / 1.057 s). So estimated accelerations'
  gradient is within the 3x target in five runs since 16:40 (2.80-2.91x); delayed links' is not
  (3.75-4.16x).
- Per-agent gains with estimated accelerations (17:20-17:30 UTC): the hand-written pass written out
  for them (each follower applies its own gains to its neighbours' means, f = K (L q) - F (L v) +
  L e: three means per stage and three transposed means, of 3n columns at once, and the gains'
  cotangents per agent against (L q - q, v - L v)). It gave JAX's gradient to 4e-15 (shared and
  mixed shared / per-agent K and F; dropping the transposed mean of K^T alpha or the leaders'
  reference term failed the test), but it was no faster than JAX's pass: value and gradient at 8x8,
  a batch of 4, `dt` 0.01 h, 0.339-0.345 against 0.338-0.342 s (the forward 0.085 s); at 32x32,
  one state, 2.18-2.19 against 2.14-2.19 s (the forward 0.48 s), with or without its means
  materialised. Not kept: such runs keep JAX's pass.

### The robust gradient once more: nothing kept (2026-12-18, 17:45-19:15 UTC)

- Tried and reverted: the forward that records ran idle sub-steps (length 0, at the final state) up
  to a whole number of the pass's chunks, so each pass took its chunks as reshapes of the record
  instead of a padded copy, and the delayed pass either read each chunk's window rows from one slice
  of the recorded sent rows (no (steps, N, n) history built) or kept the history. The reverse pass
  alone (all gains traced, alternated in one process, best of 6) fell from 0.896 to 0.831 s
  (sliced rows) and 0.815 s (with the history; 0.838 s sliced in that run), and took no page fault
  (49,000 before). But value and gradient, what the benchmark and the tuner run, did not move: six
  process pairs at 32x32 against the previous commit, 1.277 / 1.333 / 1.316 s (sliced) and 1.418 /
  1.344 / 1.278 s (history) against 1.266 / 1.413 / 1.277 and 1.332 / 1.298 / 1.323 s; at the
  tuner's 8x8 with 4 states, 0.2246 / 0.2323 against 0.2228 / 0.2250 s alternated in one process. The
  gradient's program was 240 against 245 MB of temporaries (XLA had already placed the padding's
  copy in place of most of it). Not worth a new mode of the forward.
- Found on the way: a step length that XLA cannot fold. Written as `where(i < T, dt, 0)` for every
  sub-step, the estimated pass took 0.75 against 0.69 s with the constant dt.
- Tried, not kept (delayed, reverse pass alone unless said):
  - the sources' part of the per-sub-step product done before the recursion, batched over the chunk
    (an einsum of (C, N, 24) by (C, 24, 18)), the recursion's product then (1024, 9) x (9, 18):
    1.033 against 0.903 s (the batched product cost as much as the per-sub-step one);
  - the same with one (C N, 24) x (24, 18) product at the full step (a `lax.cond` for split
    sub-steps) and the 9 columns as elementwise updates: 1.386 against 0.852 s (the 5 ring updates
    then recomputed those updates, 31 us each); the whole (N, 33) product as elementwise updates:
    1.64 / 1.23 against 0.84 s. In isolation (a scan of 2600 steps at N = 1024) the product is 107
    us per step, (1024, 9) x (9, 18) plus a precomputed part 47 us, 9 elementwise updates 22 us;
  - the rebuild of chunk c - 1 beside the recursion of chunk c (a software pipeline; XLA then runs
    them on both cores: 260 ms of kernels overlapped): 1.05 / 1.13 against 0.86-0.88 s, and unrolled
    by 2 to keep the carried chunk's buffers apart 0.944 against 0.851 s. The carried chunk was
    copied every iteration (+230 ms, then +83 ms of `copy`) and every kernel took longer while
    another ran;
  - a linear block of row cotangents, shifted per chunk, with the 5 rows a sub-step reads updated
    as one slice (no ring, no clearing): 0.880 against 0.851 s (the one update fusion took 35 us,
    as long as the five);
  - the gains' contraction as separate products without concatenated operands: 0.852 / 0.821 against
    0.838 s, then 0.803 against 0.792 s; with the stages stacked per agent, 0.942 against 0.875 s;
  - chunks of 32 sub-steps: 0.770 against 0.794 s, then 0.814 against 0.810 s; of 8: 0.873 s; of 64:
    0.886 s;
  - XLA flags `--xla_cpu_prefer_vector_width=512` and
    `--xla_cpu_enable_concurrency_optimized_scheduler=true`: value and gradient 1.27 and 1.33 s
    against 1.28 s, within the noise. XLA's fusion emitters (`--xla_cpu_use_fusion_emitters=true`, which
    `formation_jax.cli.use_elemental_codegen` turns off): value and gradient 1.578 / 1.542 against
    1.518 / 1.475 s in the same spell, but the forward 0.510 against 0.361-0.374 s, so the ratio
    fell to 3.0-3.1x only because the forward got slower. Not a gain.
- Tried, not kept (estimated): the record of every other sub-step's start, the rest rebuilt from the
  rebuilt end of the one before (pairs of sub-steps per recursion iteration). The recording forward
  alone fell from 1.26 to 1.04-1.08x the forward (7,100 page faults against 42,600), but value and
  gradient did not: 2.95 / 2.92 / 2.95x against 2.94 / 2.88 / 2.93x in three process pairs (with
  the rebuilt midpoint materialised, 2.99 / 2.90 / 2.96x against 2.97 / 2.95 / 3.04x); in the
  gradient's program its kernels took longer by about what the record saved.
- Where delayed links stand: forward 0.33-0.36 s, the recording forward 1.3x that, the reverse pass
  0.79-0.83 s (rebuild 0.34 s, about a forward; recursion 0.36 s, 138 us per sub-step of which the
  (1024, 33) x (33, 18) product is 53 us and the ring's 6 updates 41 us; contraction 0.17 s; from
  ablations with a part dropped). Each part is near what XLA on CPU does with such arrays; 3x needs
  about a fifth off the whole, which none of the above gave.
- `--only robust-gradient` with that padding, at 18:55, 18:56 and 18:57 UTC: delayed 3.64x / 3.78x /
  3.66x, estimated 2.88x / 2.98x / 2.91x; after reverting it, at 19:11, 19:12 and 19:13 UTC (the
  table above is the last): delayed 4.00x / 3.71x / 3.72x (1.415 / 1.316 / 1.341 s; JAX's pass
  7.4-8.3x), estimated 2.85x / 2.92x / 2.99x (1.057 / 1.051 / 1.077 s; JAX's 4.7-5.1x). Estimated
  accelerations stay within the 3x target, narrowly; delayed links do not.
"""


def _compiled_best(fn, args, repeats):
    """Compile ``jax.jit(fn)`` for ``args``, run it ``repeats`` times: (compile s, best run s, output)."""
    import jax

    t = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t
    times = []
    for _ in range(int(repeats)):
        t = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t)
    return compile_s, min(times), out


def _peak_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _shape(mesh):
    return tuple(int(r) for r in mesh.split("x"))


# -- workers (run in a subprocess, print one JSON line) -------------------------------
def worker_forward_jax(mesh, repeats, variant=0):
    """One forward solve with the defaults (closed-form loop, ``AffineTsit5``); ``variant=1``
    solves the loop by forward substitution at every evaluation (``network(..., reduce=False)``,
    stepped by ``FusedTsit5``), ``variant=2`` keeps the closed form but steps it stage by stage
    with ``FusedTsit5`` (the vector field evaluated for all agents at every stage)."""
    import diffrax
    import jax
    import jax.numpy as jnp

    import formation_jax as fj

    sc = fj.paper_sff(_shape(mesh))
    net = sc.network
    if int(variant) == 1:
        net = fj.network(sc.graph, net.plant, net.ref, reduce=False)
    solver = fj.FusedTsit5() if int(variant) == 2 else None
    q0, p0 = (jnp.asarray(a) for a in sc.initial_state(0))
    ts = jnp.asarray([0.0, sc.t_final])

    def run(q0, p0):
        q, p, result, steps = fj.solve(net, sc.gains, q0, p0, ts, solver=solver, rtol=TOL, atol=TOL, max_steps=20_000)
        return q[-1], result, steps

    t = time.perf_counter()
    compiled = jax.jit(run).lower(q0, p0).compile()
    compile_s = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        qf, result, steps = jax.block_until_ready(compiled(q0, p0))
        times.append(time.perf_counter() - t)
    q_ref, _ = sc.network.reference(sc.t_final)
    return dict(
        compile_s=compile_s,
        run_s=min(times),
        steps=int(steps),
        N=sc.graph.num_agents,
        ok=bool(result == diffrax.RESULTS.successful),
        final_err=float(jnp.abs(qf - q_ref).max()),
        peak_mb=_peak_mb(),
    )


def worker_forward_peer(mesh, repeats):
    from benchmarks.peer import N0, PeerNetwork

    net = PeerNetwork(_shape(mesh))
    q0, p0 = net.initial_state(0)
    T = 2 * np.pi / N0
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        y, steps, nfev = net.solve(q0, p0, T, TOL, TOL)
        times.append(time.perf_counter() - t)
    qf = y[: 3 * net.N].reshape(-1, 3)
    err = float(np.abs(qf - (net.reference(T)[0] + net.formation)).max())
    return dict(run_s=min(times), steps=steps, nfev=nfev, N=net.N, final_err=err, peak_mb=_peak_mb())


def _best_alternated(runs, args, repeats):
    """Seconds of each compiled program in ``runs`` (name -> program) called on ``args``: the
    programs alternated, best of ``repeats`` each (single timings here vary by 10-20 %)."""
    import jax

    best = {k: float("inf") for k in runs}
    for _ in range(int(repeats)):
        for k, fn in runs.items():
            t = time.perf_counter()
            jax.block_until_ready(fn(*args))
            best[k] = min(best[k], time.perf_counter() - t)
    return best


def _grad_difference(vg, vg_ref, args):
    """The largest difference of two value-and-gradient programs' gradients at ``args``, relative to
    the largest entry of the second's."""
    g, ref = np.asarray(vg(*args)[1]), np.asarray(vg_ref(*args)[1])
    return float(np.abs(g - ref).max() / np.abs(ref).max())


def worker_grad_jax(mesh, batch, repeats=3, compare=1):
    """The loss's forward, and value+grad by the default (closed-form) reverse pass; with
    ``compare`` also by diffrax's checkpointed pass, all alternated in one process."""
    import jax
    import jax.numpy as jnp

    import formation_jax as fj
    from tuning import params
    from tuning.objective import Objective

    sc = fj.paper_sff(_shape(mesh))
    q0, p0 = (jnp.asarray(a) for a in sc.initial_states(0, batch))
    par = params.shared()
    th = jnp.asarray(par.theta(sc.gains))

    def loss(adjoint):
        obj = Objective(sc.network, sc.t_final, rtol=TOL, atol=TOL, max_steps=20_000, adjoint=adjoint)
        return lambda th, q, p: obj(par.gains(th), q, p)

    f = loss("auto")
    t = time.perf_counter()
    fwd = jax.jit(f).lower(th, q0, p0).compile()
    vg = jax.jit(jax.value_and_grad(f)).lower(th, q0, p0).compile()
    compile_s = time.perf_counter() - t
    runs = {"forward_s": fwd, "grad_s": vg}
    if int(compare):
        runs["grad_checkpoint_s"] = jax.jit(jax.value_and_grad(loss("checkpoint"))).lower(th, q0, p0).compile()
    res = dict(compile_s=compile_s, loss=float(fwd(th, q0, p0)), params=int(th.size), N=sc.graph.num_agents)
    res.update(_best_alternated(runs, (th, q0, p0), repeats))
    if int(compare):
        res["grad_rel_diff"] = _grad_difference(vg, runs["grad_checkpoint_s"], (th, q0, p0))
    res["peak_mb"] = _peak_mb()
    return res


def worker_fd_peer(mesh, nparams):
    from benchmarks.peer import JB0, K0, N0, RB0, PeerNetwork

    shape = _shape(mesh)
    T = 2 * np.pi / N0
    net = PeerNetwork(shape)
    q0, p0 = net.initial_state(0)
    t = time.perf_counter()
    base = net.loss(q0, p0, T)
    one = time.perf_counter() - t
    # Central differences need 2 * nparams loss evaluations; run them for real.
    t = time.perf_counter()
    h = 1e-5
    for k in range(nparams):
        for sgn in (1, -1):
            dK = np.zeros((3, 3))
            dK[k % 3, k % 3] = sgn * h
            PeerNetwork(shape, K=K0 + dK, Jbar=JB0, Rbar=RB0).loss(q0, p0, T)
    fd_s = time.perf_counter() - t
    return dict(loss_s=one, fd_s=fd_s, nparams=nparams, loss=float(base), N=net.N, peak_mb=_peak_mb())


#: The off-ideal settings of the fixed-step section: name -> command-line flags (the same for
#: ``formation_jax.simulate`` and ``benchmarks.peer``).
SETTINGS = {
    "delayed": ["--comm", "delayed", "--delay", "0.05"],
    "sampled": ["--comm", "sampled", "--sample-period", "0.05"],
    "estimated": ["--comm", "estimated", "--filter-tau", "0.05"],
    "drops": ["--comm", "ideal", "--drop-prob", "0.1"],
    "saturation": ["--comm", "ideal", "--umax", "3"],
    "delayed + saturation + noise": ["--comm", "delayed", "--delay", "0.05", "--umax", "3", "--noise-q", "0.001"],
}


def _setting_kwargs(name):
    """SETTINGS[name] as keyword arguments of `benchmarks.peer.PeerFixedStep`."""
    flags = SETTINGS[name]
    keys = {
        "--comm": "mode",
        "--delay": "delay",
        "--sample-period": "sample_period",
        "--filter-tau": "filter_tau",
        "--drop-prob": "drop_prob",
        "--umax": "umax",
        "--noise-q": "q_std",
    }
    return {keys[f]: (v if f == "--comm" else float(v)) for f, v in zip(flags[::2], flags[1::2])}


def worker_fixed_jax(mesh, setting, repeats):
    """The compiled fixed-step solve of ``fj.simulate`` (201 saves, one orbit) in one setting, with
    XLA's elemental emitters as the commands set them for these settings."""
    from formation_jax import cli as _cli

    _cli.use_elemental_codegen()  # before JAX's backend starts
    import jax.numpy as jnp

    import formation_jax as fj
    from formation_jax import _discrete

    sc = fj.paper_sff(_shape(mesh))
    ap = argparse.ArgumentParser()
    _cli.add_setting_args(ap)  # the settings as simulate builds them from the same flags
    comm, sat, noise = _cli.setting_from_args(ap.parse_args(SETTINGS[setting.replace("_", " ")]))
    q0, p0 = (jnp.asarray(a) for a in sc.initial_state(0))
    plan = _discrete.make_plan(comm, sc.t_final, 201, None, noise)
    loop = _discrete.make_loop(sc.network, comm, sat)

    def run(q0, p0):
        r = _discrete.rollout(sc.network, sc.gains, q0, p0, comm, plan, loop, sat, noise, save=True)
        return r["q"][-1]

    compile_s, run_s, qf = _compiled_best(run, (q0, p0), repeats)
    return dict(
        compile_s=compile_s,
        run_s=run_s,
        steps=plan.num_steps,
        N=sc.graph.num_agents,
        final=np.asarray(qf[-1]).tolist(),
        peak_mb=_peak_mb(),
    )


def worker_progress(mesh, setting, repeats):
    """``fj.simulate`` with and without its progress bar (a host callback per save), compiled
    solves timed alternately in one process, best of ``repeats`` each."""
    import io

    import jax

    import formation_jax as fj
    from formation_jax import _progress
    from formation_jax import cli as _cli

    sc = fj.paper_sff(_shape(mesh))
    ap = argparse.ArgumentParser()
    _cli.add_setting_args(ap)
    comm, sat, noise = _cli.setting_from_args(ap.parse_args(SETTINGS.get(setting.replace("_", " "), [])))
    x0 = sc.initial_state(0)
    saves = 1001 if comm.is_ideal and sat is None and noise is None else 201
    kw = dict(num_saves=saves, comm=comm, saturation=sat, noise=noise, save_controls=True)

    def run(show):
        bar = _progress.Progress(1.0, "", stream=io.StringIO(), after=0.0) if show else False
        t = time.perf_counter()
        traj = fj.simulate(sc.network, x0, sc.gains, progress=bar, **kw)
        jax.block_until_ready(traj.q)
        return time.perf_counter() - t

    run(False), run(True)  # compile both
    off, on = [], []
    for _ in range(int(repeats)):
        off.append(run(False))
        on.append(run(True))
    return dict(off_s=min(off), on_s=min(on), saves=saves, N=sc.graph.num_agents)


def _progress_section(lines, mesh):
    """The cost of the progress bar: compiled solves with and without it."""
    lines += [
        f"## The progress bar's cost ({mesh}, one orbit)\n",
        "`fj.simulate(..., progress=bar)` (a host callback at about 50 of the save points) against the same call "
        "without it, compiled, alternated in one process, best of 5 each (`python -m benchmarks.run "
        f"--only progress`). Measured {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.\n",
        "| setting | saves | without s | with s | cost |",
        "|---|---|---|---|---|",
    ]
    for name in ("ideal", "delayed", "sampled"):
        r = _spawn("progress", mesh, name, 5)
        print("progress", name, r, flush=True)
        if "error" in r:
            lines.append(f"| {name} | error: {r['error']} |")
            continue
        cost = 100 * (r["on_s"] / r["off_s"] - 1)
        lines.append(f"| {name} | {r['saves']} | {r['off_s']:.3f} | {r['on_s']:.3f} | {cost:+.1f} % |")
    lines.append("")


def worker_contractivity(mesh, spread, repeats):
    """The contractivity check of per-agent gains (``--gain-spread``): `fj.contractivity_margin`
    against the same search with every agent at every eps (NumPy eigenvalues, the definition)."""
    import formation_jax as fj
    from formation_jax import analysis

    gains = fj.paper_sff(_shape(mesh), gain_spread=float(spread)).gains
    times = []
    for _ in range(int(repeats)):
        t = time.perf_counter()
        ours = fj.contractivity_margin(gains)
        times.append(time.perf_counter() - t)
    t = time.perf_counter()
    every = analysis._margin_every_agent(gains)
    every_s = time.perf_counter() - t
    return dict(ours_s=min(times), every_s=every_s, margin=ours[0], eps=ours[1], every_margin=every[0],
                every_eps=every[1], N=int(np.shape(gains.K)[0]))  # fmt: skip


def _contractivity_section(lines, mesh):
    """The contractivity check of per-agent gains against the search over every agent."""
    lines += [
        f"## The contractivity check of per-agent gains ({mesh})\n",
        "`fj.contractivity_margin(gains)` for `--gain-spread` gains (K_i, Rb_i scaled per agent) against the same "
        "grid-and-golden search over eps with every agent's N(eps) at every eps (NumPy `eigvals`, what the check "
        "did before), in one process; ours best of 3 (`python -m benchmarks.run --only contractivity`). "
        f"Measured {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.\n",
        "| gain spread | N | ours s | every agent s | speed-up | margin (ours) | margin (every agent) | eps (ours) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for spread in (0.2, 0.05):
        r = _spawn("contractivity", mesh, spread, 3)
        print("contractivity", spread, r, flush=True)
        if "error" in r:
            lines.append(f"| {spread} | error: {r['error']} |")
            continue
        lines.append(
            f"| {spread} | {r['N']} | {r['ours_s']:.3f} | {r['every_s']:.1f} | {r['every_s'] / r['ours_s']:.0f}x | "
            f"{r['margin']:.10g} | {r['every_margin']:.10g} | {r['eps']:.3g} |"
        )
    lines.append("")


#: The robust losses of the gradient section: name -> the link setting (`formation_jax.Comm` keywords).
ROBUST_GRADIENTS = {"delayed": dict(mode="delayed", delay=0.05), "estimated": dict(mode="estimated", filter_tau=0.05)}


def worker_robust_grad(mesh, setting, repeats=5):
    """The fixed-step loss (one state, one orbit) in ``setting``: its forward solve, and its value
    and gradient with respect to K by the default reverse pass and by JAX's checkpointed one
    (``FixedStep(adjoint=...)``), alternated in one process, best of ``repeats``."""
    from formation_jax import cli as _cli

    _cli.use_elemental_codegen()  # as the tuner sets it
    import jax
    import jax.numpy as jnp

    import formation_jax as fj

    sc = fj.paper_sff(_shape(mesh))
    q0, p0 = (jnp.asarray(a) for a in sc.initial_state(0))
    comm = fj.Comm(**ROBUST_GRADIENTS[setting])
    K0 = jnp.asarray(sc.gains.K)

    models = {a: fj.FixedStep(sc.network, comm, sc.t_final, adjoint=a) for a in ("auto", "checkpoint")}

    def loss(adjoint):
        model = models[adjoint]
        return lambda K: model(fj.Gains(K=K, Jbar=sc.gains.Jbar, Rbar=sc.gains.Rbar), q0, p0)["loss"]

    t = time.perf_counter()
    runs = {"forward_s": jax.jit(loss("auto")).lower(K0).compile()}
    runs["grad_s"] = jax.jit(jax.value_and_grad(loss("auto"))).lower(K0).compile()
    compile_s = time.perf_counter() - t
    runs["grad_checkpoint_s"] = jax.jit(jax.value_and_grad(loss("checkpoint"))).lower(K0).compile()
    best = _best_alternated(runs, (K0,), repeats)
    plan = models["auto"].plan
    res = dict(compile_s=compile_s, N=sc.graph.num_agents, substeps=plan.num_substeps, peak_mb=_peak_mb())
    res.update(best, grad_rel_diff=_grad_difference(runs["grad_s"], runs["grad_checkpoint_s"], (K0,)))
    return res


def _robust_gradient_section(lines, mesh):
    """The robust losses' gradients at N = 1024 against their forward solves (issue target: 3x)."""
    del mesh  # the target's size
    mesh = "32x32"
    lines += [
        "## Gradient of the robust loss (N = 1024)\n",
        "The fixed-step loss of one state over one orbit at 32x32 (`FixedStep(net, comm)(gains, q0, p0)"
        '["loss"]`, what robust tuning differentiates), its value and gradient with respect to K, and the same '
        'by JAX\'s reverse mode of the checkpointed scan (`adjoint="checkpoint"`), alternated in one process, '
        "best of 5 (`python -m benchmarks.run --only robust-gradient`). Both settings have a hand-written "
        "pass (`formation_jax/_adjoint.py`, `formation_jax/_adjoint_estimated.py`). The target is a gradient within 3x "
        "the forward solve. "
        f"Measured {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.\n",
        "| setting | sub-steps | forward s | gradient s | gradient / forward | JAX's pass s | its ratio "
        "| largest difference | peak MB |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name in ROBUST_GRADIENTS:
        r = _spawn("robust-grad", mesh, name)
        print("robust gradient", name, r, flush=True)
        if "error" in r:
            lines.append(f"| {name} | error: {r['error']} |")
            continue
        f = r["forward_s"]
        lines.append(
            f"| {name} | {r['substeps']} | {f:.3f} | {r['grad_s']:.3f} | {r['grad_s'] / f:.2f}x "
            f"| {r['grad_checkpoint_s']:.3f} | {r['grad_checkpoint_s'] / f:.2f}x | {r['grad_rel_diff']:.1e} "
            f"| {r['peak_mb']:.0f} |"
        )
    lines.append("")


#: The tuning runs users start (the README's), by name: the flags after ``--agents 64``.  Each runs
#: with the default method (L-BFGS) and with ``--method adam``.
TUNING_RUNS = {
    "default (ideal)": [],
    "estimated": ["--comm", "estimated", "--filter-tau", "0.05"],
    "delayed": ["--comm", "delayed", "--delay", "0.05"],
}
TUNING_METHODS = {"L-BFGS": [], "Adam": ["--method", "adam"]}


def _tuning_section(lines, mesh):
    """Whole tuning runs (`python -m tuning.optimize --agents 64 ...`), cold compilation cache: wall
    time, steps, how the run stopped, the loss, and for the ideal run the gap to the optimum."""
    del mesh  # the runs are the README's, at 64 agents
    lines += [
        "## Whole tuning runs (64 agents, cold compilation cache)\n",
        "`python -m tuning.optimize --agents 64 FLAGS --out DIR` (the figure included), one run each, in "
        "fresh processes with an empty compilation cache (`python -m benchmarks.run --only tuning`). There is "
        "no NumPy peer of the tuner; the target is 60 s each. For the ideal run, the closed-form expected loss "
        "of the final gains against the best identical gains' (`tuning.best_identical_gains`). Measured "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.\n",
        "| run | flags | method | wall s | peak MB | stopped | steps | validation loss start -> final "
        "| above the optimum |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    runs = [
        (name, method, flags + extra) for name, flags in TUNING_RUNS.items() for method, extra in TUNING_METHODS.items()
    ]
    with tempfile.TemporaryDirectory() as tmp:
        for name, method, flags in runs:
            key = name.split()[0] + "-" + method
            out, peak = os.path.join(tmp, key), os.path.join(tmp, key + ".kb")
            cmd = ["/usr/bin/time", "-f", "%M", "-o", peak, sys.executable, "-m", "tuning.optimize", "--agents", "64"]
            cmd += [*flags, "--out", out]
            wall, rc, stdout = _wall(cmd, env={CACHE_ENV: os.path.join(tmp, "xla-" + key)})
            print("tuning", name, method, wall, rc, stdout[-400:], flush=True)
            if rc:
                lines.append(f"| {name} | | {method} | error: exit {rc} |")
                continue
            with open(peak) as fh:
                peak_mb = int(fh.read().split()[-1]) / 1024
            with open(os.path.join(out, "gains.json")) as fh:
                meta = json.load(fh)
            e = meta.get("expected_loss")
            gap = f"{100 * (e['final'] / e['best'] - 1):.2f} %" if e and e["best"] else "-"
            shown = f"`{' '.join(flags)}`" if flags else "(none)"
            lines.append(
                f"| {name} | {shown} | {method} | {wall:.1f} | {peak_mb:.0f} | {meta['stopped']} "
                f"| {meta['steps_run']} | {meta['loss_initial']:.6g} -> {meta['loss_final']:.6g} | {gap} |"
            )
    lines.append("")


def worker_fixed_peer(mesh, setting):
    from benchmarks.peer import N0, PeerFixedStep, PeerNetwork

    net = PeerNetwork(_shape(mesh))
    q0, p0 = net.initial_state(0)
    fixed = PeerFixedStep(net, 2 * np.pi / N0, 201, **_setting_kwargs(setting.replace("_", " ")))
    t = time.perf_counter()
    q, _, _ = fixed.run(q0, p0)
    run_s = time.perf_counter() - t
    return dict(run_s=run_s, steps=200 * fixed.stride, N=net.N, final=q[-1][-1].tolist(), peak_mb=_peak_mb())


EXPLICIT = {
    "per-agent gains": ["--gain-spread", "0.2"],
    "per-agent masses": ["--mass-spread", "0.2"],
    "CW model, nonlinear truth": ["--model", "cw", "--truth", "nonlinear"],
}
EXPLICIT_TOL = 1e-8  # the simulate command's default rtol = atol


def _explicit_kwargs(setting):
    """EXPLICIT[setting] as keywords of `formation_jax.paper_sff` (and of `PeerNetwork.hetero`)."""
    flags = dict(zip(EXPLICIT[setting][::2], EXPLICIT[setting][1::2]))
    kw = {k[2:].replace("-", "_"): float(v) for k, v in flags.items() if k.endswith("spread")}
    model = flags.get("--model", "nonlinear")
    return kw, model


def worker_explicit_jax(mesh, setting, repeats):
    """The compiled adaptive solve (201 saves, one orbit, Tsit5) of a setting without the loop's closed
    form (per-agent gains or masses, a model that is not the plant: formation_jax integrates the agents'
    errors there, the peer solves the loop at every evaluation)."""
    from formation_jax import cli as _cli

    _cli.use_elemental_codegen()  # as the simulate command sets it for these settings
    import jax.numpy as jnp

    import formation_jax as fj

    kw, model = _explicit_kwargs(setting.replace("_", " "))
    truth = {"model": model, "truth": "nonlinear"} if model != "nonlinear" else {}
    sc = fj.paper_sff(_shape(mesh), **kw, **truth)
    assert not sc.network._closed_form(sc.gains)
    q0, p0 = (jnp.asarray(a) for a in sc.initial_state(0))
    ts = jnp.linspace(0.0, sc.t_final, 201)
    tol = EXPLICIT_TOL

    def run(q0, p0):
        q, p, result, steps = fj.solve(sc.network, sc.gains, q0, p0, ts, rtol=tol, atol=tol, max_steps=100_000)
        return q[-1], result, steps

    compile_s, run_s, (qf, _, steps) = _compiled_best(run, (q0, p0), repeats)
    q_ref, _ = sc.network.reference(sc.t_final)
    err = float(jnp.abs(qf - q_ref).max())
    return dict(
        compile_s=compile_s,
        run_s=run_s,
        steps=int(steps),
        N=sc.graph.num_agents,
        final_err=err,
        peak_mb=_peak_mb(),
    )


def worker_explicit_peer(mesh, setting):
    from benchmarks.peer import N0, PeerNetwork

    kw, model = _explicit_kwargs(setting.replace("_", " "))
    net = PeerNetwork.hetero(_shape(mesh), model=model, **kw)
    q0, p0 = net.initial_state(0)
    T = 2 * np.pi / N0
    t = time.perf_counter()
    y, steps, nfev = net.solve(q0, p0, T, EXPLICIT_TOL, EXPLICIT_TOL)
    run_s = time.perf_counter() - t
    qf = y[: 3 * net.N].reshape(-1, 3)
    err = float(np.abs(qf - (net.reference(T)[0] + net.formation)).max())
    return dict(run_s=run_s, steps=steps, nfev=nfev, N=net.N, final_err=err, peak_mb=_peak_mb())


def _side_by_side(lines, kind, mesh, settings):
    """Run the ``{kind}-jax`` and ``{kind}-peer`` workers of each setting in fresh processes; yield
    (name, flags, ours, peer), or add an error row to ``lines`` for a setting where one failed."""
    for name, flags in settings.items():
        key = name.replace(" ", "_")
        ours = _spawn(f"{kind}-jax", mesh, key, 2)
        peer = _spawn(f"{kind}-peer", mesh, key)
        print(kind, name, ours, peer, flush=True)
        if "error" in ours or "error" in peer:
            lines.append(f"| {name} | error: {ours.get('error', '')} {peer.get('error', '')} |")
            continue
        yield name, flags, ours, peer


def _whole_pair(mesh, flags, peer_flags, tmp, name):
    """Wall times of the whole simulate command (cold compilation cache of its own) and of the
    peer's command, or NaN for both if either failed."""
    sim = [sys.executable, "-m", "formation_jax.simulate", "--mesh", mesh, *flags, "--num-saves", "201"]
    cache = os.path.join(tmp, "xla-" + name.replace(" ", "_").replace(",", ""))
    w, rc, _ = _wall([*sim, "--out", os.path.join(tmp, "out.npz")], env={CACHE_ENV: cache})
    wp, rcp, _ = _wall([sys.executable, "-m", "benchmarks.peer", "--mesh", mesh, *peer_flags])
    return (float("nan"), float("nan")) if rc or rcp else (w, wp)


def _explicit_section(lines, mesh):
    """Per-agent gains, masses and a mismatched model: no closed form of the loop."""
    lines += [
        f"## The explicit loop: per-agent gains, masses, model mismatch ({mesh}, one orbit, 201 saves)\n",
        "Where the loop has no closed form formation_jax integrates every agent's error: with the exact model "
        "(per-agent gains, masses) it solves the loop at the saved points only, with a model that differs in "
        "its potential (CW on the nonlinear truth) once per evaluation as well (wavefronts on a mesh); the "
        "peer solves it at every evaluation in every row. "
        "formation_jax's compiled adaptive solve (Tsit5, second call, "
        f"best of 2) against `benchmarks.peer.PeerNetwork` (SciPy RK45, SuperLU solve of the loop), both at "
        f"rtol = atol = {EXPLICIT_TOL:g} (the simulate command's default). Whole process: "
        "`python -m formation_jax.simulate --mesh M FLAGS --num-saves 201 --out F` (cold compilation cache, "
        "the contractivity check of per-agent gains included) against `python -m benchmarks.peer --mesh M "
        "FLAGS` (`python -m benchmarks.run --only explicit`). Measured "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.\n",
        "| setting | flags | steps | compile s | solve s | peer steps | peer s | solve vs peer | agent-steps/s "
        "| peak MB | peer peak MB | final max abs q error km (ours, peer) | whole s | peer whole s | whole vs peer |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    with tempfile.TemporaryDirectory() as tmp:
        for name, flags, ours, peer in _side_by_side(lines, "explicit", mesh, EXPLICIT):
            peer_flags = [f for f in flags if f not in ("--truth", "nonlinear")]
            peer_flags += ["--rtol", str(EXPLICIT_TOL), "--atol", str(EXPLICIT_TOL)]
            w, wp = _whole_pair(mesh, flags, peer_flags, tmp, name)
            rate = ours["N"] * ours["steps"] / ours["run_s"]
            lines.append(
                f"| {name} | `{' '.join(flags)}` | {ours['steps']} | {ours['compile_s']:.1f} | {ours['run_s']:.2f} | "
                f"{peer['steps']} | {peer['run_s']:.1f} | {peer['run_s'] / ours['run_s']:.1f}x | {rate:.3g} | "
                f"{ours['peak_mb']:.0f} | {peer['peak_mb']:.0f} | {ours['final_err']:.3g}, {peer['final_err']:.3g} | "
                f"{w:.1f} | {wp:.1f} | {wp / w:.1f}x |"
            )
    lines.append("")


def _fixed_step(lines, mesh, whole=True):
    """The off-ideal section: every setting, ours and the peer side by side."""
    lines += [
        f"## Off the ideal network: fixed-step RK4 ({mesh}, one orbit, 201 saves)\n",
        "`formation_jax.simulate` with a non-ideal setting (the compiled solve: second call, best of 2, with "
        "the XLA flags the commands set, `formation_jax.cli.use_elemental_codegen`) "
        "against `benchmarks.peer.PeerFixedStep`, a NumPy RK4 of the same semantics on the same grid "
        "(dt = 0.005 h or less, steps split at packets and at the multiples of the delay; drops and noise from "
        "NumPy's generator). Whole "
        "process: `python -m formation_jax.simulate --mesh M FLAGS --num-saves 201 --out F` (cold "
        "compilation cache) against `python -m benchmarks.peer --mesh M FLAGS`. Measured "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.\n",
        "| setting | flags | steps | compile s | solve s | peer s | solve vs peer | agent-steps/s | peak MB "
        "| peer peak MB | whole s | peer whole s | whole vs peer |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, flags, ours, peer in _side_by_side(lines, "fixed", mesh, SETTINGS):
            w, wp = _whole_pair(mesh, flags, flags, tmp, name) if whole else (float("nan"), float("nan"))
            rate = ours["N"] * ours["steps"] / ours["run_s"]
            lines.append(
                f"| {name} | `{' '.join(flags)}` | {ours['steps']} | {ours['compile_s']:.1f} | {ours['run_s']:.2f} | "
                f"{peer['run_s']:.1f} | {peer['run_s'] / ours['run_s']:.1f}x | {rate:.3g} | {ours['peak_mb']:.0f} | "
                f"{peer['peak_mb']:.0f} | {w:.1f} | {wp:.1f} | {wp / w:.1f}x |"
            )
            out[name] = (ours, peer, w, wp)
    lines.append("")
    return out


WORKERS = {
    "progress": worker_progress,
    "contractivity": worker_contractivity,
    "fixed-jax": worker_fixed_jax,
    "fixed-peer": worker_fixed_peer,
    "explicit-jax": worker_explicit_jax,
    "explicit-peer": worker_explicit_peer,
    "forward-jax": worker_forward_jax,
    "forward-peer": worker_forward_peer,
    "grad-jax": worker_grad_jax,
    "fd-peer": worker_fd_peer,
    "robust-grad": worker_robust_grad,
}


def _spawn(kind, *args, timeout=3600):
    cmd = [sys.executable, "-m", "benchmarks.run", "--worker", kind, *map(str, args)]
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=_env(), timeout=timeout)
    if out.returncode != 0:
        return dict(error=out.stderr.strip().splitlines()[-1] if out.stderr.strip() else "failed")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _env(**extra):
    """The subprocesses' environment: this checkout first on the path, and no compilation cache
    unless one is given (a cache set by the user would turn compile times into load times)."""
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", CACHE_ENV)}
    env.update(PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""), **{CACHE_ENV: "off"})
    env.update(extra)
    return env


def _wall(cmd, until=None, timeout=3600, env=None):
    """Wall time of a whole command (or until a line containing `until` appears on stderr)."""
    env = _env(**(env or {}))
    t = time.perf_counter()
    if until is None:
        out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env, timeout=timeout)
        return time.perf_counter() - t, out.returncode, out.stdout.strip()
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, cwd=ROOT, env=env)
    buf = ""
    while True:
        ch = proc.stderr.read(1)
        if not ch:
            break
        buf += ch
        if until in buf:
            dt = time.perf_counter() - t
            proc.kill()
            proc.wait()
            return dt, 0, ""
    proc.wait()
    return time.perf_counter() - t, proc.returncode, buf[-300:]


def _whole_processes(lines):
    """Whole command-line runs, import and compile included.  Our commands keep their compiled
    programs in a persistent cache (``FORMATION_JAX_CACHE_DIR``): "cold" is a run with an empty
    cache (a fresh machine, or new shapes), "warm" a later run of the same command.  The peer has
    nothing to cache.  Every command runs twice, interleaved, and the faster run counts (a cold
    run gets a new empty cache each time): a single run here can take 3x longer in a slow spell."""
    lines += [
        "## Whole processes (import and compile included)\n",
        "Our commands run with a fresh, empty compilation cache (cold) and then again with it (warm); the "
        "commands run twice each, interleaved with each other, and the faster run counts.\n",
        "| job | wall s | note |",
        "|---|---|---|",
    ]
    sim = [sys.executable, "-m", "formation_jax.simulate", "--mesh", "128x128", "--num-saves", "2"]
    sim += ["--rtol", str(TOL), "--atol", str(TOL)]
    peer = [sys.executable, "-m", "benchmarks.peer", "--mesh", "128x128"]
    with tempfile.TemporaryDirectory() as tmp:
        # One cache directory per command, so that each "cold" run is cold: the later commands
        # would otherwise load the small programs (network, initial state) an earlier one compiled.
        def cache(name):
            return {CACHE_ENV: os.path.join(tmp, "xla-" + name)}

        colds, warms, peers, codes = [], [], [], []
        for k in range(2):  # interleaved, best of 2 of each: the machine's speed drifts between processes
            t, rc, _ = _wall(sim, env=cache(f"simulate-{k}"))  # a new, empty cache: cold
            colds.append(t)
            codes.append(rc)
            warms.append(_wall(sim, env=cache(f"simulate-{k}"))[0])  # the same cache again: warm
            peers.append(_wall(peer)[0])
        cold, warm, peer_s = min(colds), min(warms), min(peers)
        lines.append(
            f"| `python -m formation_jax.simulate --mesh 128x128` (rtol 1e-6), cold cache (best of 2: {colds[0]:.2f}, "
            f"{colds[1]:.2f}) | {cold:.1f} | exit {max(codes)} |"
        )
        lines.append(f"| the same, warm cache (best of 2: {warms[0]:.2f}, {warms[1]:.2f}) | {warm:.1f} | |")
        both = f"{peers[0]:.2f}, {peers[1]:.2f}"
        lines.append(f"| `python -m benchmarks.peer --mesh 128x128` (best of 2: {both}) | {peer_s:.1f} | |")
        lines.append(f"| ratio peer / ours | cold {peer_s / cold:.2f}x, warm {peer_s / warm:.2f}x | |")
        mc = [sys.executable, "-m", "tuning.montecarlo", "--agents", "64", "--samples", "1024", "--out", tmp]
        opt = [sys.executable, "-m", "tuning.optimize", "--agents", "64", "--out", os.path.join(tmp, "opt")]
        mcs, firsts, codes = [], [], []
        for k in range(2):  # best of 2 cold runs (each with a new empty cache), interleaved
            t, rc, _ = _wall(mc, env=cache(f"montecarlo-{k}"))
            mcs.append(t)
            codes.append(rc)
            firsts.append(_wall(opt, until="step    1/", env=cache(f"optimize-{k}"))[0])
        mc_warm, _, _ = _wall(mc, env=cache("montecarlo-1"))
        mc_cold, first = min(mcs), min(firsts)
        lines.append(
            f"| `python -m tuning.montecarlo --agents 64 --samples 1024`, cold cache (best of 2: {mcs[0]:.1f}, "
            f"{mcs[1]:.1f}) | {mc_cold:.1f} | exit {max(codes)}; warm cache: {mc_warm:.1f} s |"
        )
        lines.append(
            f"| `python -m tuning.optimize --agents 64`, until its first step is shown, cold cache (best of 2: "
            f"{firsts[0]:.1f}, {firsts[1]:.1f}) | {first:.1f} | |"
        )
    print("whole", cold, warm, peer_s, mc_cold, mc_warm, first, flush=True)
    return dict(cold=cold, warm=warm, peer=peer_s, mc=mc_cold, first_step=first)


def _machine():
    cpu = "unknown"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import jax
    import scipy

    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return (
        f"{cpu}, {os.cpu_count()} cores, {mem:.0f} GiB; Python {platform.python_version()}, "
        f"jax {jax.__version__}, numpy {np.__version__}, scipy {scipy.__version__}"
    )


def _targets(fwd, slope, g, fd, whole, big1, g64):
    """The performance issue's targets against this run's numbers."""
    rows = []

    def add(name, value, ok):
        rows.append(f"| {name} | {value} | {'yes' if ok else 'no'} |")

    o, p = fwd.get("128x128", ({}, {}))
    if "run_s" in o and "run_s" in p:
        add("forward N = 16384: >= 20x the peer", f"{p['run_s'] / o['run_s']:.2f}x", p["run_s"] / o["run_s"] >= 20)
        rate = o["N"] * o["steps"] / o["run_s"]
        add("forward N = 16384: >= 4e6 agent-steps/s", f"{rate:.3g}", rate >= 4e6)
    if slope is not None:
        add("run-time log-log slope N = 1024 -> 262144 <= 1.1", f"{slope:.2f}", slope <= 1.1)
    if g and fd and "grad_s" in g and "fd_s" in fd:
        r = g["grad_s"] / g["forward_s"]
        add(f"gradient <= 3x the forward solve (N = {g['N']})", f"{r:.2f}x", r <= 3)
        if fd.get("N") == g["N"]:
            fd_total = fd["fd_s"] * 15 / fd.get("nparams", 15)  # 2 x 15 solves (extrapolated in --quick)
            add(
                "gradient >= 10x faster than central differences with the peer",
                f"{fd_total / g['grad_s']:.1f}x",
                fd_total / g["grad_s"] >= 10,
            )
    if whole:
        for kind in ("cold", "warm"):
            add(
                f"whole process 128x128 >= 3x faster than the peer's ({kind} compilation cache)",
                f"{whole['peer'] / whole[kind]:.2f}x",
                whole["peer"] / whole[kind] >= 3,
            )
        add("montecarlo --agents 64 --samples 1024 within 30 s (cold cache)", f"{whole['mc']:.1f} s", whole["mc"] <= 30)
        add(
            "optimize --agents 64 shows its first step within 30 s (cold cache)",
            f"{whole['first_step']:.1f} s",
            whole["first_step"] <= 30,
        )
    if big1 and "run_s" in big1:
        add(
            "N = 10^6 one orbit within 5 min",
            f"{big1['run_s']:.0f} s run + {big1['compile_s']:.0f} s compile",
            big1["run_s"] + big1["compile_s"] <= 300,
        )
        add("N = 10^6 within 4 GB peak", f"{big1['peak_mb']:.0f} MB", big1["peak_mb"] <= 4096)
    if g64 and "peak_mb" in g64:
        add("gradient at N = 65536 within 8 GB", f"{g64['peak_mb']:.0f} MB", g64["peak_mb"] <= 8192)
        r64 = g64["grad_s"] / g64["forward_s"]  # one timing each (the N = 1024 row is the best of 3)
        add("gradient <= 3x the forward solve at N = 65536 (one timing)", f"{r64:.2f}x", r64 <= 3)
    if not rows:
        return []
    return [
        "## Targets (from the performance issue) against this run\n",
        "| target | measured | met |",
        "|---|---|---|",
        *rows,
        "",
    ]


def _replace_section(path, section):
    """Put ``section`` (lines starting with its "## " heading) into the file at ``path`` in place of
    the section with the same heading, or before the notes on what was tried."""
    text = open(path).read() if os.path.exists(path) else ""
    head = section[0].split("(")[0]
    lines = text.splitlines()
    start = next((i for i, line in enumerate(lines) if line.startswith(head)), None)
    if start is None:
        start = next((i for i, line in enumerate(lines) if line.startswith("## What was tried")), len(lines))
        end = start
    else:
        end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")), len(lines))
    new = lines[:start] + "\n".join(section).splitlines() + [""] + lines[end:]
    with open(path, "w") as fh:
        fh.write("\n".join(new) + "\n")


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.run")
    ap.add_argument("--quick", action="store_true", help="small subset, about two minutes")
    ap.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "RESULTS.md"))
    ap.add_argument(
        "--only",
        choices=["fixed", "explicit", "progress", "contractivity", "tuning", "robust-gradient"],
        help="run one section and replace it in --out (fixed: the off-ideal fixed-step settings at 128x128; "
        "explicit: per-agent gains, masses and model mismatch at 128x128; "
        "progress: the progress bar's cost; contractivity: the check of per-agent gains; tuning: the "
        "README's tuning runs at 64 agents; robust-gradient: the fixed-step loss's gradient at N = 1024)",
    )
    ap.add_argument("--worker", nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        kind, *rest = args.worker
        conv = [int(a) if a.lstrip("-").isdigit() else a for a in rest[1:]]
        print(json.dumps(WORKERS[kind](rest[0], *conv)))
        return 0

    if args.only:
        section = []
        sections = {
            "fixed": _fixed_step,
            "explicit": _explicit_section,
            "progress": _progress_section,
            "contractivity": _contractivity_section,
            "tuning": _tuning_section,
            "robust-gradient": _robust_gradient_section,
        }
        sections[args.only](section, "32x32" if args.quick else "128x128")
        _replace_section(args.out, section)
        print(f"wrote {args.out}")
        return 0

    meshes = ["8x8", "32x32"] if args.quick else ["8x8", "32x32", "128x128", "512x512"]
    lines = [
        f"# Benchmarks\n\nMachine: {_machine()}.\n",
        f"Command: `python -m benchmarks.run{' --quick' if args.quick else ''}` "
        f"({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}). One orbit (11.84 h), Tsit5 (formation_jax) vs "
        f"RK45 (peer), rtol = atol = {TOL:g}, float64; each row's jobs run in fresh subprocesses.\n",
        "## Forward solve\n",
        "| N | mesh | compile s | run s | steps | agent-steps/s | peak MB | peer run s | peer steps | "
        "peer peak MB | speed-up (peer s / ours s) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    fwd = {}
    for mesh in meshes:
        rep = 3 if _shape(mesh)[0] <= 32 else 1
        ours = _spawn("forward-jax", mesh, rep)
        peer = _spawn("forward-peer", mesh, rep)
        fwd[mesh] = (ours, peer)
        print(mesh, ours, peer, flush=True)
        if "error" in ours or "error" in peer:
            lines.append(f"| {mesh} | error: {ours.get('error', '')} {peer.get('error', '')} |")
            continue
        rate = ours["N"] * ours["steps"] / ours["run_s"]
        lines.append(
            f"| {ours['N']} | {mesh} | {ours['compile_s']:.2f} | {ours['run_s']:.3f} | {ours['steps']} | {rate:.3g} | "
            f"{ours['peak_mb']:.0f} | {peer['run_s']:.3f} | {peer['steps']} | {peer['peak_mb']:.0f} | "
            f"{peer['run_s'] / ours['run_s']:.2f}x |"
        )
    lines += [
        "\nThe rows above are the defaults: the acceleration loop in closed form (exact, O(N) per "
        "evaluation; `Network._accelerations_reduced`, used when the controller's model is the plant and "
        "the mass and gains are shared), and Tsit5 stepped by `AffineTsit5`: in closed form every agent "
        "follows one shared affine map, so a step's stages run on 2n + 1 basis rows and one "
        "(N, 2n + 1) x (2n + 1, 4n) product applies them to all agents (the same steps and states as "
        "stage-by-stage Tsit5, to round-off). The same problem stepped stage by stage (`FusedTsit5`, the "
        "vector field of all agents at each of the 7 stages), and the loop solved by explicit forward "
        "substitution at every evaluation like the peer's sparse triangular solve "
        "(`network(..., reduce=False)`, also `FusedTsit5`):\n",
        "| N | mesh | stage by stage: run s | steps | vs peer | explicit loop: run s | steps | vs peer | "
        "default / explicit |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for mesh in meshes:
        rep = 3 if _shape(mesh)[0] <= 32 else 1
        st = _spawn("forward-jax", mesh, rep, 2)
        ex = _spawn("forward-jax", mesh, rep, 1)
        print(mesh, "stages", st, "explicit", ex, flush=True)
        ours, peer = fwd[mesh]
        if "error" in ex or "error" in st or "run_s" not in peer or "run_s" not in ours:
            lines.append(f"| {mesh} | error: {st.get('error', '')} {ex.get('error', '')} |")
            continue
        lines.append(
            f"| {ex['N']} | {mesh} | {st['run_s']:.3f} | {st['steps']} | {peer['run_s'] / st['run_s']:.2f}x | "
            f"{ex['run_s']:.3f} | {ex['steps']} | {peer['run_s'] / ex['run_s']:.2f}x | "
            f"{ex['run_s'] / ours['run_s']:.1f}x faster |"
        )
    lines.append("")
    big = [m for m in meshes if _shape(m)[0] >= 32]
    if len(big) >= 2:
        ns = [fwd[m][0]["N"] for m in big if "run_s" in fwd[m][0]]
        ts = [fwd[m][0]["run_s"] for m in big if "run_s" in fwd[m][0]]
        slope = np.polyfit(np.log(ns), np.log(ts), 1)[0]
        lines.append(f"\nLog-log slope of our run time from N = {ns[0]} to {ns[-1]}: **{slope:.2f}**.\n")

    gmesh = "8x8" if args.quick else "32x32"
    g = _spawn("grad-jax", gmesh, 1)
    fd = _spawn("fd-peer", gmesh, 15 if not args.quick else 3)
    print("grad", g, fd, flush=True)
    lines += ["## Gradient of the loss (docs/model.md, one initial state)\n"]
    if "error" not in g and "error" not in fd:
        nfd = 15 if not args.quick else 3
        fd_total = fd["fd_s"] * (15 / nfd)
        lines += [
            "| N | params | compile s | forward s | value+grad s | grad / forward | peer loss s | "
            "peer central differences s (30 solves) | speed-up vs peer FD |",
            "|---|---|---|---|---|---|---|---|---|",
            f"| {g['N']} | {g['params']} | {g['compile_s']:.1f} | {g['forward_s']:.3f} | {g['grad_s']:.3f} | "
            f"{g['grad_s'] / g['forward_s']:.2f} | {fd['loss_s']:.3f} | {fd_total:.2f}"
            f"{'' if nfd == 15 else ' (extrapolated from 6)'} | {fd_total / g['grad_s']:.1f}x |",
            f"\nLoss values: ours {g['loss']:.8g}, peer {fd['loss']:.8g}.\n",
        ]
        if "grad_checkpoint_s" in g:
            lines.append(
                f"The value+grad above is the closed-form reverse pass (the default in the paper's setting). "
                f"diffrax's checkpointed pass (`Objective(adjoint='checkpoint')`), alternated with it in the "
                f"same process: {g['grad_checkpoint_s']:.3f} s, {g['grad_checkpoint_s'] / g['forward_s']:.2f}x "
                f"the forward; the two gradients differ by {g['grad_rel_diff']:.1e} (max relative).\n"
            )
    else:
        lines.append(f"error: {g.get('error', '')} {fd.get('error', '')}\n")

    _fixed_step(lines, "32x32" if args.quick else "128x128", whole=not args.quick)
    if not args.quick:
        _explicit_section(lines, "128x128")
    _contractivity_section(lines, "32x32" if args.quick else "128x128")
    if not args.quick:
        _robust_gradient_section(lines, None)
        whole = _whole_processes(lines)
        _tuning_section(lines, None)
        big1 = _spawn("forward-jax", "1000x1000", 1)
        print("1e6", big1, flush=True)
        lines += ["\n## N = 10^6 (1000x1000), one orbit\n"]
        if "error" not in big1:
            lines.append(
                f"compile {big1['compile_s']:.1f} s, run {big1['run_s']:.1f} s, {big1['steps']} steps, "
                f"{big1['N'] * big1['steps'] / big1['run_s']:.3g} agent-steps/s, peak {big1['peak_mb']:.0f} MB, "
                f"final max |q error| {big1['final_err']:.3g} km.\n"
            )
        else:
            lines.append(f"error: {big1['error']}\n")
        g64 = _spawn("grad-jax", "256x256", 1, 1, 0)  # one timing, closed-form pass only
        print("grad 65536", g64, flush=True)
        if "error" not in g64:
            lines.append(
                f"Gradient at N = 65536 (256x256, one state): value+grad {g64['grad_s']:.1f} s, forward "
                f"{g64['forward_s']:.1f} s, peak {g64['peak_mb']:.0f} MB.\n"
            )
    lines += _targets(
        fwd,
        slope if len(big) >= 2 else None,
        locals().get("g"),
        locals().get("fd"),
        locals().get("whole"),
        locals().get("big1"),
        locals().get("g64"),
    )
    with open(args.out, "w") as fh:
        fh.write("\n".join(lines) + "\n" + LEVERS)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
