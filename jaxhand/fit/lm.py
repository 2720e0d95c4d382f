"""The reformulation: the outside-voxel penalty (plus the other residual groups of
:mod:`jaxhand.fit.objective`) as nonlinear least squares, solved by ``optimistix``
Levenberg-Marquardt through the same :func:`skin`.

The solve (:func:`solve`) runs optimistix's LM one ``step`` at a time inside a
``lax.while_loop`` with a static trace length and a traced step cap, so the per-iteration
trace (cost, inside rate, pose) comes out with the solution, a batch of frames shares one
compiled loop, and one compiled solve (:func:`solve_jit`) serves every round of a fit.
With several start hypotheses (``LMSettings.starts``) every digit is curled by each
fraction (:func:`curl_start`), each is solved, each digit keeps the hypothesis that
explains its own data best (:func:`digit_costs`), and the combination is polished; an
optional second round (``refine``) repeats this around the result. The rounds share one
curl and one pick program (the smaller round's table padded); traced (``fit_batch``'s
``vmap``), they are one ``lax.scan`` (:func:`_rounds_scanned`), so the batched program holds
one hypotheses solve and one polish.

What it holds: :func:`solve` (and :func:`solve_jit`, :func:`solve_length`),
:func:`curl_start`, :func:`digit_costs`, :func:`hypotheses_round`, :func:`lm_core` and
:func:`fit_lm`. The residuals and their Jacobian are in :mod:`jaxhand.fit.objective`, the coverage data in
:mod:`jaxhand.fit.coverage`, the settings in :mod:`jaxhand.fit.settings`. (``Coverage``,
``make_coverage``, ``contour_samples``, ``N_CONTOUR``, ``residuals`` and
``residuals_and_jacobian`` stay importable from here, as before the split.)
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..cpu_options import FITTER_OPTIONS
from ..errors import FitError
from ..field import Field
from ..parallel import thread_map
from ..program_cache import cached_jit
from ..tracing import f32, is_traced
from ..hand import DIGITS, HandModel, skin
from .coverage import (FOREARM_PART, N_CONTOUR, Coverage, assign_contours, candidate_parts,  # noqa: F401
                       contour_samples, coverage_candidates, coverage_residuals, empty_coverage, make_coverage)
from .penalty import inside_rate, outside_distance
from .pose import DIGIT_DOFS, DISTAL_FLEX, PROXIMAL_FLEX, check_pose, free_dofs
from .objective import N_PARTS, explicit_residuals, residual_args, residuals, residuals_and_jacobian  # noqa: F401
from .result import FitResult, fit_status
from .settings import LMSettings, needs_coverage

__all__ = ["solve", "solve_jit", "solve_length", "curl_start", "digit_costs", "digit_costs_of", "hypotheses_round",
           "lm_core", "fit_lm",
           # kept from before the split (their home is jaxhand.fit.coverage / .residuals)
           "residuals", "Coverage", "make_coverage", "contour_samples", "N_CONTOUR"]

#: Parts of the hand model and its coverage candidates (``objective.N_PARTS``).
_N_PARTS = N_PARTS
_DIGIT_PARTS = slice(1, 1 + len(DIGITS))


def solve(model, field, pose0, prior, cover, settings: LMSettings, max_steps: int, cap=None, stall=0):
    """LM from ``pose0`` (31,) for at most ``max_steps`` (static: the trace's length) steps,
    fewer when optimistix's tolerances end it, or fewer: ``cap`` (a number, traced: one
    compiled solve serves every round of a fit), or when it stalls: ``stall`` > 0 (traced;
    the polishes pass ``settings.stall_steps``, the hypotheses 0) ends it once its cost fell
    by at most ``settings.stall_rtol`` over its last ``stall`` steps,
    the prior pulling toward ``prior`` (31,). Returns ``(pose, trace_pose (max_steps + 1,
    31), trace_cost (max_steps + 1,), iterations, done, parts)``; the rows after the last
    step repeat its state. Traceable (no jit of its own; :func:`solve_jit` is the jitted one).

    ``parts``: what the hypotheses' pick reads at the final pose
    (``objective._digit_parts``), taken from the solver's last accepted evaluation
    (optimistix keeps its auxiliary output), so that :func:`digit_costs_of` needs no
    evaluation of its own."""
    free = free_dofs(settings.freeze_wrist)
    fn = explicit_residuals(free, settings.objective, settings.forearm, settings.out_rows, settings.sil_rows,
                            parts=True)
    args = residual_args(model, field, pose0, prior, cover, settings)

    # Imported here, not at the top: importing optimistix (and lineax) takes 0.3-0.5 s, and a
    # process whose solve is a stored program (jaxhand.program_cache) never traces it.
    import lineax as lx
    import optimistix as optx

    solver = optx.LevenbergMarquardt(rtol=settings.rtol, atol=settings.atol,
                                     linear_solver=lx.Normal(lx.Cholesky()))
    tags = frozenset()
    x0 = pose0[jnp.asarray(free)]
    f_struct, aux_struct = jax.eval_shape(lambda: fn(x0, args))
    state0 = solver.init(fn, x0, args, {}, f_struct, aux_struct, tags)
    # The solver state holds closures (linear operators) next to arrays: carry the arrays
    # through the loop and close over the rest, which no step changes.
    dyn0, static = eqx.partition(state0, eqx.is_array)
    cap = max_steps if cap is None else jnp.minimum(cap, max_steps)

    def running(carry):
        _, _, _, done, k, _, _ = carry
        return (k <= cap) & ~done

    def body(carry):
        x, dyn, _, _, k, tx, tc = carry
        state = eqx.combine(dyn, static)
        x2, state2, _ = solver.step(fn, x, args, {}, state, tags)
        term, _ = solver.terminate(fn, x2, args, {}, state2, tags)
        # ``state2.f_info`` holds the residuals at ``x2`` (the last accepted point).
        cost2 = 0.5 * jnp.sum(state2.f_info.residual ** 2)
        bad = ~(jnp.all(jnp.isfinite(x2)) & jnp.isfinite(cost2))
        dyn2, _ = eqx.partition(state2, eqx.is_array)
        tc = tc.at[k].set(cost2)
        if settings.stall_steps > 0:  # a stall: little progress over the last ``stall`` steps
            little = tc[jnp.maximum(k - stall, 0)] - cost2 <= settings.stall_rtol * jnp.abs(cost2)
            term = term | ((stall > 0) & (k >= stall) & little)
        return x2, dyn2, cost2, term | bad, k + 1, tx.at[k].set(x2), tc

    # Step 1 evaluates the start (optimistix accepts its first step at ``y0``), so row k of
    # the trace is the state after k updates (accepted or rejected), row 0 the start. The
    # loop ends at the cap or when the solver stops (under ``vmap``: when every lane has).
    n = max_steps + 1
    carry0 = (x0, dyn0, jnp.array(jnp.inf, jnp.float32), jnp.array(False), jnp.array(0),
              jnp.zeros((n,) + x0.shape, x0.dtype), jnp.zeros((n,), jnp.float32))
    x, dyn, cost, done, k, tx, tc = jax.lax.while_loop(running, body, carry0)
    after = jnp.arange(n) >= k
    tx = jnp.where(after[:, None], x, tx)
    tc = jnp.where(after, cost, tc)
    tp = jax.vmap(lambda xi: args.base.at[jnp.asarray(free)].set(xi))(tx)
    return tp[-1], tp, tc, jnp.clip(k - 1, 0, max_steps), done, eqx.combine(dyn, static).aux


#: :func:`solve` jitted: ``settings`` and ``max_steps`` static, ``cap`` traced, so the
#: hypothesis, polish and refine solves of a fit (called one by one) share one program.
solve_jit = cached_jit(solve, static_argnames=("settings", "max_steps"), cpu_options=FITTER_OPTIONS)


def digit_costs(model, field, hp, cover, settings: LMSettings):
    """Per hypothesis and digit (thumb, index, middle, ring, little) data cost (K, 5) of
    the hypotheses ``hp`` (K, 31): squared outside distances of the digit's vertices plus
    squared coverage residuals of the contour samples *attributed* to the digit.

    A sample is attributed to the digit that explains it best in any hypothesis (the
    digit of its nearest candidate in the hypothesis where it is nearest), the same for
    every hypothesis: a digit curled into the palm's hull then pays for the silhouette it
    leaves unexplained (attributing by each hypothesis' own nearest candidate would give
    that digit no samples and a cost near zero)."""
    part = jnp.asarray(model.part)
    cpart = jnp.asarray(candidate_parts(model, settings.forearm))

    def one(pose):
        v = skin(model, pose)
        d = settings.w_out * outside_distance(field, v)
        c_out = jax.ops.segment_sum(d * d, part, num_segments=_N_PARTS)
        cand = coverage_candidates(model, pose, v, settings.forearm)
        assign = assign_contours(cover, cand)
        rc = settings.w_cover * coverage_residuals(cover, cand, assign, settings.cover_cap_mm)
        return c_out, rc, cpart[assign].reshape(-1)

    return digit_costs_of(*jax.vmap(one)(hp))


def digit_costs_of(c_out, rc, owner):
    """:func:`digit_costs` (K, 5) from its parts per hypothesis: the squared outside
    distances per part ``c_out`` (K, 7), the weighted coverage residuals ``rc`` (K, S) and
    the part of each sample's assigned candidate ``owner`` (K, S) (int, or float32 as the
    solve returns it). The solves return these of their final poses (:func:`solve`), so the
    pick reads them instead of evaluating the hypotheses again."""
    owner = owner.astype(jnp.int32)
    best = jnp.argmin(rc, axis=0)  # (S,) the hypothesis explaining each sample best
    attr = jnp.take_along_axis(owner, best[None], axis=0)[0]
    onehot = jax.nn.one_hot(attr, _N_PARTS, dtype=rc.dtype)  # (S, 7)
    return (c_out + (rc * rc) @ onehot)[:, _DIGIT_PARTS]


def _fractions(c) -> tuple[float, float]:
    """A curl entry (a number, or ``(a, b)``) as its (proximal, distal) fractions."""
    return (float(c), float(c)) if isinstance(c, (int, float)) else (float(c[0]), float(c[1]))


def _curl(model, pose0, ab):
    """:func:`curl_start` with the fractions ``ab`` (2,) an array (traced or not)."""
    out = pose0
    for dofs, frac in ((PROXIMAL_FLEX, ab[0]), (DISTAL_FLEX, ab[1])):
        flex = jnp.asarray(dofs)
        hi = model.upper[flex]
        moved = jnp.clip(pose0[flex] + frac * hi, model.lower[flex], hi)
        out = out.at[flex].set(jnp.where(frac != 0, moved, pose0[flex]))  # a zero fraction leaves them
    return out


def curl_start(model, pose0, c):
    """``pose0`` with every flexion DOF moved a fraction ``c`` of its upper limit (a
    number), or ``c = (a, b)``: the proximal flexions (finger MP, thumb CM abduction and
    MP) by ``a`` and the distal ones (PIP, DIP, thumb IP) by ``b``. A zero curl is
    ``pose0`` itself; any other is :func:`_curl_starts`' one compiled program (called eagerly,
    e.g. for each of a frame's start hypotheses, not a dozen one-by-one operations)."""
    if _fractions(c) == (0.0, 0.0):
        return pose0
    return _curl_starts(model, pose0, _fraction_table((c,), 1))[0]


def solve_length(settings: LMSettings) -> int:
    """The step cap of the one compiled solve that serves every round of an ``lm`` fit
    (each round passes its own cap)."""
    return max(settings.max_steps, settings.start_steps, settings.refine_steps, settings.refine_polish)


def _fraction_table(curls, width: int) -> jnp.ndarray:
    """The curls' fractions (width, 2), padded to ``width`` rows by repeating the last one
    (a repeated hypothesis changes no pick: ties go to the first)."""
    fr = [_fractions(c) for c in curls]
    return f32(fr + [fr[-1]] * (width - len(fr)))


@cached_jit(cpu_options=FITTER_OPTIONS)
def _curl_starts(model, center, fractions):
    """``center`` curled by each row of ``fractions`` (K, 2): the starts (K, 31)."""
    return jax.vmap(lambda ab: _curl(model, center, ab))(fractions)


def _solve_starts(model, field, starts, n, prior, cover, settings, length, cap):
    """The first ``n`` of the ``starts`` (K, 31) solved for at most ``cap`` steps. Traced
    (inside ``lm_core``'s callers' ``jit`` / ``vmap``): one batched solve of all K, stacked
    outputs; called eagerly: one call of :func:`solve_jit` each, a list of K outputs, the
    last one repeated after the n-th (on the CPU the starts one by one are faster than a
    batch, where a finished start keeps computing until the last one ends, and they share
    the polish's compiled program), side by side on the CPU's threads
    (:func:`jaxhand.parallel.thread_map`: the same outputs as one after the other)."""
    if is_traced(starts):
        return jax.vmap(lambda s0: solve_jit(model, field, s0, prior, cover, settings, length, cap))(starts)
    rows = np.asarray(starts)  # one transfer: each eager slice of a device array is a dispatch (~0.12 ms)

    def one(i):  # blocks: the thread holds the solve until it is done (jaxhand.parallel)
        return jax.block_until_ready(solve_jit(model, field, rows[i], prior, cover, settings, length, cap))

    outs = thread_map(one, range(n), key=("solve", settings, length, cover.outside.shape, model.verts.shape))
    return outs + [outs[-1]] * (int(starts.shape[0]) - n)


@cached_jit(static_argnames=("rows",), cpu_options=FITTER_OPTIONS)
def _pick(outs, rows):
    """From the solved hypotheses (stacked, or a list of one output each): per digit the
    hypothesis that explains that digit's data best, combined into one pose; the rows of
    the trace of the hypothesis with the lowest total cost, and its iterations."""
    if isinstance(outs, list):
        outs = jax.tree.map(lambda *a: jnp.stack(a), *outs)
    hp, htp, htc, hit, _, parts = outs
    costs = digit_costs_of(*parts)  # (K, 5): what digit_costs gives of the poses hp
    best_total = jnp.argmin(htc[:, -1])
    combined = hp[best_total]
    pick = jnp.argmin(costs, axis=0)  # (5,)
    for k, dofs in enumerate(DIGIT_DOFS):
        idx = jnp.asarray(dofs)
        combined = combined.at[idx].set(hp[pick[k]][idx])
    return combined, htp[best_total, :rows], htc[best_total, :rows], hit[best_total]


def hypotheses_round(model, field, center, prior, cover, settings, curls, hsteps, polish_steps, width=None):
    """Every digit curled by each entry of ``curls`` from ``center`` (see
    :func:`curl_start`), each solved for ``hsteps``; per digit the hypothesis that
    explains that digit's data best; the combination polished for ``polish_steps``.
    Returns ``(pose, segments, iterations, done)``, ``segments`` the trace's pieces
    ``[(trace_pose, trace_cost, rows), ...]`` (the best hypothesis's rows, then the
    polish's). Every solve is :func:`solve_jit` with the cap :func:`solve_length`;
    ``width`` (at least ``len(curls)``) pads the hypotheses' table, so that rounds of
    different sizes share the curl and pick programs."""
    length = solve_length(settings)
    starts = _curl_starts(model, center, _fraction_table(curls, width or len(curls)))
    outs = _solve_starts(model, field, starts, len(curls), prior, cover, settings, length, hsteps)
    combined, tp1, tc1, it1 = _pick(outs, hsteps + 1)
    pose, tp2, tc2, it2, done, _ = solve_jit(model, field, combined, prior, cover, settings, length, polish_steps,
                                             settings.stall_steps)
    return pose, [(tp1, tc1, hsteps + 1), (tp2, tc2, polish_steps + 1)], [it1, it2], done


def _rounds_scanned(model, field, pose0, cover, settings, rounds, width):
    """The hypothesis ``rounds`` (``[(curls, hsteps, polish_steps), ...]``, each from the
    last one's pose) as one ``lax.scan`` when traced: a single hypotheses solve and a
    single polish in the program, whatever the number of rounds, every round's table
    padded to ``width``; the caps are traced. What :func:`hypotheses_round` one after the
    other returns."""
    length = solve_length(settings)
    table = jnp.stack([_fraction_table(c, width) for c, _, _ in rounds])  # (R, width, 2)
    caps = jnp.asarray([(h, p) for _, h, p in rounds])  # (R, 2)

    def body(center, x):
        fr, cap = x
        starts = _curl_starts(model, center, fr)
        outs = _solve_starts(model, field, starts, width, pose0, cover, settings, length, cap[0])
        combined, tp1, tc1, it1 = _pick(outs, length + 1)
        pose, tp2, tc2, it2, done, _ = solve_jit(model, field, combined, pose0, cover, settings, length, cap[1],
                                                 settings.stall_steps)
        return pose, (tp1, tc1, it1, tp2, tc2, it2, done)

    pose, (tp1, tc1, it1, tp2, tc2, it2, done) = jax.lax.scan(body, pose0, (table, caps))
    segments, its = [], []
    for r, (_, h, p) in enumerate(rounds):
        segments += [(tp1[r], tc1[r], h + 1), (tp2[r], tc2[r], p + 1)]
        its += [it1[r], it2[r]]
    return pose, segments, its, done[-1]


@cached_jit(static_argnames=("rows",), cpu_options=FITTER_OPTIONS)
def _finish(model, field, pose, segments, its, rows):
    """The kept trace (the segments' first ``rows`` rows each, concatenated), its inside
    rate, the iterations' sum, whether the fit is finite and the last inside rate (an
    eager slice of the trace would be a dispatch of its own)."""
    tp = jnp.concatenate([t[:r] for (t, _), r in zip(segments, rows)])
    tc = jnp.concatenate([c[:r] for (_, c), r in zip(segments, rows)])
    tr = jax.vmap(lambda p: inside_rate(model, field, p))(tp)
    ok = jnp.all(jnp.isfinite(pose)) & jnp.all(jnp.isfinite(tc))
    return tp, tc, tr, sum(its), ok, tr[-1]


def lm_core(model, field, pose0, cover, settings: LMSettings):
    """The ``lm`` fit from ``pose0`` (31,): ``(pose, trace_pose (T, 31), trace_cost (T,),
    trace_inside (T,), iterations, done, ok)`` (what :func:`fit_lm` wraps and
    :func:`jaxhand.fit.fit_batch` vmaps). Called eagerly it runs a few compiled programs,
    one solve among them for every round; traced, it traces into the caller's program."""
    return _lm_core(model, field, pose0, cover, settings)[:7]


def _lm_core(model, field, pose0, cover, settings: LMSettings):
    """:func:`lm_core`'s outputs and, eighth, the last inside rate (``trace_inside[-1]``,
    computed in the finishing program: an eager slice is a dispatch of its own)."""
    curls = tuple(settings.starts) if settings.objective == "full" else (0.0,)
    length = solve_length(settings)
    # Hypotheses: every digit curled by each fraction; then per digit the hypothesis that
    # explains that digit's data best, and a polish. The second round (``refine``) repeats
    # it around the result: digits that settled in a wrong valley (bent at the wrong joint,
    # curled too far) get nearby alternatives.
    rounds = [(curls, settings.start_steps, settings.max_steps)] if len(curls) > 1 else []
    if settings.objective == "full" and settings.refine:
        rounds.append((((0.0, 0.0),) + tuple(settings.refine), settings.refine_steps, settings.refine_polish))
    width = max((len(c) for c, _, _ in rounds), default=0)
    segments, its = [], []
    if len(curls) == 1:
        start = curl_start(model, pose0, curls[0])
        pose, tp, tc, it, done, _ = solve_jit(model, field, start, pose0, cover, settings, length, settings.max_steps,
                                              settings.stall_steps)
        segments, its = [(tp, tc, settings.max_steps + 1)], [it]
    if len(rounds) > 1 and is_traced(pose0):
        pose, seg, it, done = _rounds_scanned(model, field, pose0, cover, settings, rounds, width)
        segments, its = segments + seg, its + it
    else:
        for c, hsteps, polish in rounds:
            pose, seg, it, done = hypotheses_round(model, field, pose if segments else pose0, pose0, cover, settings,
                                                   c, hsteps, polish, width)
            segments, its = segments + seg, its + it
    tp, tc, tr, it, ok, last = _finish(model, field, pose, [(t, c) for t, c, _ in segments], its,
                                       tuple(r for _, _, r in segments))
    return pose, tp, tc, tr, it, done, ok, last


def fit_lm(model: HandModel, field: Field, init_pose, settings: LMSettings = LMSettings(), *,
           coverage: Coverage | None = None) -> FitResult:
    """Fit by Levenberg-Marquardt from ``init_pose`` (31,).

    ``coverage``: the silhouette data of the coverage term (:func:`make_coverage`);
    required when ``settings.objective == "full"`` and ``w_cover > 0``. ``status``:
    ``"converged"``, ``"max_iter"`` or ``"nan"`` (a NaN in the residuals or the Jacobian
    ended the solve; ``ok`` false).
    """
    p0 = check_pose(init_pose, "init_pose")
    if coverage is None:
        if needs_coverage("lm", settings):
            raise FitError("fit_lm: the coverage term needs `coverage=make_coverage(masks, cameras)` "
                           "(or set w_cover=0 / objective='paper')")
        coverage = empty_coverage()
    pose, tp, tc, tr, it, done, ok, last = _lm_core(model, field, p0, coverage, settings)
    ok_b = bool(ok)
    return FitResult(pose=pose, trace_pose=tp, trace_cost=tc, trace_inside=tr, iterations=it,
                     inside_rate=last, ok=ok_b, status=fit_status(bool(done), ok_b), method="lm")
