"""The fused way of running a chunk: every trial and step of a chunk in one Pallas kernel.

On a GPU the XLA path (:mod:`jaxattn.trainer.chunk_xla`) launches its step's kernels once per
dependent step, and at paper scale (500 runs, 500,000 dependent steps) that launch latency is
the whole wall time. Here each GPU program owns ``block`` runs, one lane each, and runs a whole
chunk of trials x steps with no launch in between: tables stay in global memory, each step
gathers its rows, and the pending update is stored in place (Triton, through Pallas).

The kernel runs the trainer's one algorithm (:mod:`jaxattn.core.algorithm`) on a *vector of runs*,
one lane each, through an :class:`~jaxattn.core.algorithm.Access` of its own:

  * the task's ``reset_from_noise``, ``step_from_noise`` and reference policies, called with
    every state leaf a ``[block]`` vector (they are elementwise single-run code);
  * its ``features(state, params)``, the observation as a tuple of per-run scalars
    (``observe`` is their stack; Triton has no small non-power-of-two axes), and
    :func:`~jaxattn.core.mesh.prefix_cells` for the layer cells;
  * table rows read by pointer loads, and each update stored in place by a masked store.

Random numbers are the trainer's own (:func:`jaxattn.core.draws.chunk_draws`): drawn for the whole
chunk outside the kernel, with the same ``fold_in`` keys, and passed in. A run's successes on
this path therefore equal the XLA path's trial by trial, and its tables agree to float32
rounding (the two compilers may contract ``a + b*c`` into an FMA in different places).

A task runs here when :func:`unsupported` returns None: it needs ``features``, scalar state
leaves, scalar reset-noise leaves and ``[max_steps]`` step-noise leaves, and no ``decides``
(actions lasting several steps keep the XLA path, whose semi-Markov bookkeeping is not ported).
The MJX guiding task cannot lower to Triton at all (its physics is gathers, scans and
while loops over contacts), so it always takes the XLA path.

On a CPU, ``interpret=True`` runs the same kernel through XLA: slow, for tests.

Compile time: the draws are lowered with JAX's GPU kernel for threefry
(``jax_threefry_gpu_kernel_lowering``, :meth:`PallasChunk.lowering`), which computes the same
bits as its default lowering (XLA's own ops, unrolled and inlined into every use, which XLA's
GPU compiler takes long over); the XLA path keeps the default, which fuses its per-trial draws
into its step.
"""

from __future__ import annotations

import contextlib
import functools
import itertools
import math
import sys
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from jaxattn.core import algorithm
from jaxattn.core.draws import choice_uniforms, chunk_draws
from jaxattn.core.learners import Layers, LearnerParams
from jaxattn.core.mesh import prefix_cells
from jaxattn.trainer.options import DEFAULT, CompileOptions


def rng_kernel_lowering(on: bool = True):
    """A context in which JAX lowers threefry to its GPU kernel (``on``) or to XLA ops.

    The switch is JAX's ``jax_threefry_gpu_kernel_lowering``, set for the lowering done inside
    only (JAX keeps it per thread); off a GPU it changes nothing. JAX has it as a config state,
    not a public context manager: where a JAX version lacks it, this does nothing.
    """
    from jax._src import config as jax_config

    state = getattr(jax_config, "threefry_gpu_kernel_lowering", None)
    return state(on) if state is not None else contextlib.nullcontext()


@contextlib.contextmanager
def precise_sqrt_lowering():
    """A context in which a Pallas kernel's float32 square roots lower to Triton's
    ``tt.precise_sqrt`` (PTX ``sqrt.rn.f32``, correctly rounded) instead of libdevice's
    ``__nv_sqrtf``, whose precision follows the NVVM reflect flags that the compiler sets
    (Triton 3.9 on its own gives ``sqrt.approx.ftz.f32``). Not the library's default: which of
    the two matches XLA's square root bit for bit on a GPU is to be measured there.
    It swaps one entry of Pallas' private table of Triton lowering rules, for the lowering done
    inside, and yields True; a JAX without that table or op keeps its own rule (yields False)."""
    try:
        from jax._src.lib.triton import dialect as tt
        from jax._src.pallas.triton import lowering as triton_lowering

        rules, precise = triton_lowering.triton_lowering_rules, tt.precise_sqrt
    except (ImportError, AttributeError):
        yield False
        return
    default = rules[jax.lax.sqrt_p]

    def rule(ctx, x, **params):
        if ctx.avals_in[0].dtype == jnp.float32 and ctx.context.platform == "cuda":
            return precise(x)
        return default(ctx, x, **params)

    rules[jax.lax.sqrt_p] = rule
    try:
        yield True
    finally:
        rules[jax.lax.sqrt_p] = default


def unsupported(task) -> str | None:
    """Why ``task`` cannot run in the kernel, or None if it can."""
    if getattr(task, "decides", None) is not None:
        return "its actions last several steps (decides): the kernel has no semi-Markov updates"
    if not callable(getattr(task, "features", None)):
        return "it has no elementwise features(state, params) (the observation as scalars)"
    return None


def _as_kernel_dtype(x):
    """Triton refs of bools are awkward: bools travel as int32 and are compared back."""
    return x.astype(jnp.int32) if x.dtype == jnp.bool_ else x


@dataclass(frozen=True)
class PallasChunk:
    """A chunk of trials of every run as one Pallas kernel; the same interface and numbers as
    :class:`jaxattn.trainer.chunk_xla.XlaChunk` (``chunk_fn``, ``reference_names``)."""

    task: Any
    layers: Layers
    chunk: int
    record_returns: bool = False
    interpret: bool = False
    options: CompileOptions = DEFAULT  # block, draws_layout, prefetch, threefry lowering

    def __post_init__(self):
        why = unsupported(self.task)
        if why is not None:
            raise ValueError(f"run.backend = 'pallas': task {type(self.task).__name__}: {why}")

    @property
    def block(self) -> int:
        return self.options.block

    @property
    def draws_layout(self) -> str:
        return self.options.draws_layout

    @property
    def draws_axis(self) -> int:
        """The axis of every leaf of :meth:`draws_fn` that holds the lanes of the sets."""
        return 0 if self.draws_layout == "lanes" else 1

    @property
    def reference_names(self) -> tuple[str, ...]:
        return tuple(self.task.references)

    def lowering(self, runs: int | None = None, trials: int | None = None):
        """The context to lower :meth:`chunk_fn` in (``jax.jit(...).lower``) for a run of
        ``runs`` (per device) x ``trials`` (None: unknown, taken as short): threefry's GPU kernel
        lowering where :meth:`~jaxattn.trainer.options.CompileOptions.threefry_kernel_for` says so,
        XLA's own ops elsewhere."""
        return rng_kernel_lowering(self.options.threefry_kernel_for(runs, trials))

    def chunk_fn(self, tables, set_keys, trial0, n_valid, lparams: LearnerParams, tparams):
        """Advance all runs by ``chunk`` trials; see :meth:`XlaChunk.chunk_fn`: the draws
        (:meth:`draws_fn`), then the kernel on them (:meth:`kernel_fn`), as one program."""
        drawn = self.draws_fn(set_keys, trial0, lparams, tparams)
        return self.kernel_fn(tables, drawn, n_valid, lparams, tparams)

    def draws_fn(self, set_keys, trial0, lparams: LearnerParams, tparams):
        """The chunk's random draws (:func:`jaxattn.core.draws.chunk_draws`) as the kernel reads
        them: ``(reset_noise, step_noise, uniforms)``, every leaf 2-D with the lanes of its sets
        set-major on axis :attr:`draws_axis`. With ``draws_layout="steps"``: reset leaves
        [C, S*W], step leaves [C*T, S*W] and the learners' choice uniforms [C*T, S*L] (``lparams``
        gives L); with ``"lanes"`` the same transposed: [S*W, C], [S*W, C*T] and [S*L, C*T].

        :func:`jaxattn.trainer.train.train` compiles this and :meth:`kernel_fn` as two programs on
        two threads at once, and runs them one after the other per chunk.
        """
        n_trials = self.chunk
        n_sets, n_sweep, n_learners = lparams.epsilon.shape
        reset_noise, step_noise, uniforms = chunk_draws(
            self.task, set_keys, trial0, n_trials, tparams, n_learners
        )  # [C, S, W, ...], [C, S, W, T, ...], [C, S, L, T]
        for x in jax.tree.leaves(reset_noise):
            if x.ndim != 3:
                raise ValueError("run.backend = 'pallas': reset noise leaves must be scalars")
        for x in jax.tree.leaves(step_noise):
            if x.ndim != 4:
                raise ValueError("run.backend = 'pallas': step noise leaves must be [max_steps]")
        return self._laid(reset_noise, step_noise, uniforms, n_sets * n_sweep, n_sets * n_learners)

    def _laid(self, reset_noise, step_noise, uniforms, sw: int, sl: int):
        """The chunk's draws ([C, S, W, ...] and [C, S, L, T] leaves) laid out as the kernel
        reads them (:meth:`draws_fn`): ``sw`` = S*W lanes of task noise, ``sl`` = S*L of
        choice uniforms."""
        n_trials = self.chunk
        if self.draws_layout == "lanes":

            def laid(x, lanes):  # [C, lanes(, T)] -> [lanes, C(* T)]
                return jnp.moveaxis(x.reshape(n_trials, lanes, -1), 0, 1).reshape(lanes, -1)
        else:

            def laid(x, lanes):  # [C, lanes(, T)] -> [C(* T), lanes]
                return jnp.moveaxis(x.reshape(n_trials, lanes, -1), 1, 2).reshape(-1, lanes)

        return (
            jax.tree.map(lambda x: laid(x, sw), reset_noise),
            jax.tree.map(lambda x: laid(x, sw), step_noise),
            laid(uniforms, sl),
        )

    def draws_shapes(self, lparams: LearnerParams, tparams):
        """The shapes and dtypes of :meth:`draws_fn`'s output (``jax.ShapeDtypeStruct``s), from
        one trial's draw of the task, laid out by the same code as the chunk's draws, without a
        trace of the whole chunk's draws: :func:`jaxattn.trainer.train.train` traces the kernel with
        them first, and the draws program beside the kernel's compile.
        ``lparams`` and ``tparams`` may be arrays or shapes ([S, W, L] and [W] leaves)."""
        n_sets, n_sweep, n_learners = lparams.epsilon.shape
        one = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), tparams)
        key = jax.eval_shape(lambda: jax.random.key(0))
        reset, step = jax.eval_shape(self.task.draw_trial, key, one)
        uniforms = jax.eval_shape(lambda k: choice_uniforms(self.task, k, 0, 0), key)

        def chunk_of(x, lanes):  # one trial's leaf -> the chunk's, [C, lanes, ...]
            return jax.ShapeDtypeStruct((self.chunk, lanes) + x.shape, x.dtype)

        sw, sl = n_sets * n_sweep, n_sets * n_learners
        return jax.eval_shape(
            functools.partial(self._laid, sw=sw, sl=sl),
            jax.tree.map(lambda x: chunk_of(x, sw), reset),
            jax.tree.map(lambda x: chunk_of(x, sw), step),
            chunk_of(uniforms, sl),
        )

    def kernel_fn(self, tables, drawn, n_valid, lparams: LearnerParams, tparams):
        """Advance all runs by ``chunk`` trials on the draws ``drawn`` of :meth:`draws_fn`."""
        task, layers, n_trials = self.task, self.layers, self.chunk
        n_sets, n_sweep, n_learners = lparams.epsilon.shape
        n_refs = len(task.references)
        n_runs = n_learners + n_refs
        n_l = n_sets * n_sweep * n_learners  # the learner runs, with tables
        n = n_sets * n_sweep * n_runs
        block = self.block
        if self.interpret:
            # The interpreter turns a masked store into a gather and a scatter, so lanes that
            # alias another's table row (padding, references) would race with it: use a block
            # that divides both the learner lanes and all lanes (programs run one by one).
            g = math.gcd(n, n_l)
            block = max(b for b in range(1, min(block, g) + 1) if g % b == 0)
        n_prog = -(-n // block)
        k_layers = layers.n_layers

        roles = functools.partial(
            _lane_roles, n_l=n_l, n_learners=n_learners, n_refs=n_refs, n_sweep=n_sweep
        )
        zeros = jnp.zeros(n - n_l, jnp.float32)
        lp = jax.tree.map(lambda x: x.reshape((n_l,) + x.shape[3:]), lparams)
        lp_rows = jnp.concatenate(
            [lp.alpha.T, lp.lam.T, jnp.stack([lp.epsilon, lp.gamma, lp.bias])]
        ).astype(jnp.float32)
        lp_rows = jnp.concatenate([lp_rows, jnp.broadcast_to(zeros, (len(lp_rows), n - n_l))], 1)
        tp_leaves, tp_def = jax.tree.flatten(tparams)
        tp_dtypes = [x.dtype for x in tp_leaves]
        if n_sweep == 1:  # one value of each task parameter: scalars (one load each)
            tp_runs = [_as_kernel_dtype(x.reshape(1)) for x in tp_leaves]
        else:  # each lane's sweep value's
            sweep = roles(jnp.arange(n, dtype=jnp.int32))["set_sweep"] % n_sweep
            tp_runs = [_as_kernel_dtype(x[sweep]) for x in tp_leaves]

        reset_noise, step_noise, u_in = drawn
        r_leaves, r_def = jax.tree.flatten(reset_noise)
        z_leaves, z_def = jax.tree.flatten(step_noise)
        r_dtypes = [x.dtype for x in r_leaves]
        z_dtypes = [x.dtype for x in z_leaves]
        r_in = [_as_kernel_dtype(x) for x in r_leaves]
        z_in = [_as_kernel_dtype(x) for x in z_leaves]

        n_in = 2 + len(tp_runs) + len(r_in) + len(z_in) + 1
        widths = [t.shape[1] for t in tables]
        kernel = functools.partial(
            _kernel,
            spec=_Spec(
                task=task,
                layers=layers,
                n=n,
                block=block,
                trials=n_trials,
                tp=(tp_def, tuple(tp_dtypes)),
                reset=(r_def, tuple(r_dtypes)),
                step=(z_def, tuple(z_dtypes)),
                n_tp=len(tp_runs),
                tp_scalar=n_sweep == 1,
                roles=roles,
                n_reset=len(r_in),
                n_step=len(z_in),
                record_returns=self.record_returns,
                prefetch=self.options.prefetch,
                lanes_major=self.draws_layout == "lanes",
            ),
        )
        per_trial = [jnp.int32, jnp.int32] + ([jnp.float32] if self.record_returns else [])
        out_shape = [jax.ShapeDtypeStruct((n_l, w), jnp.float32) for w in widths] + [
            jax.ShapeDtypeStruct((n_trials, n_prog * block), dt) for dt in per_trial
        ]
        call = _pallas_call(
            kernel,
            n_prog,
            tuple(out_shape),
            {n_in + k: k for k in range(k_layers)},
            self.interpret,
            block,
        )
        outs = call(
            jnp.reshape(n_valid, (1,)).astype(jnp.int32),
            lp_rows,
            *tp_runs,
            *r_in,
            *z_in,
            u_in,
            *tables,
        )
        tables, per = tuple(outs[:k_layers]), outs[k_layers:]

        def shaped(x):  # [C, lanes] -> [S, W, R, C]
            x_l = x[:, :n_l].reshape(n_trials, n_sets, n_sweep, n_learners)
            x_p = x[:, n_l:n].reshape(n_trials, n_sets, n_sweep, n_refs)
            return jnp.moveaxis(jnp.concatenate([x_l, x_p], 3), 0, -1)

        out = {"success": shaped(per[0]) != 0, "finite": shaped(per[1]) != 0}
        if self.record_returns:
            out["returns"] = shaped(per[2])
        return tables, out


@dataclass(frozen=True)
class _Spec:
    task: Any
    layers: Layers
    n: int
    block: int
    trials: int
    tp: tuple
    reset: tuple
    step: tuple
    n_tp: int
    tp_scalar: bool  # one value of each task parameter for all lanes (no sweep)
    roles: Any  # _lane_roles with the kernel's sizes
    n_reset: int
    n_step: int
    record_returns: bool
    prefetch: bool
    lanes_major: bool  # the draws' layout (PallasChunk.draws_layout == "lanes")


def _lane_roles(lane, *, n_l: int, n_learners: int, n_refs: int, n_sweep: int) -> dict:
    """What each lane (int32 vector) runs, from its index and the static sizes alone.

    The learner runs come first (lane = table row), then the references, each part set-major.
    Per lane: ``set_sweep`` (set * W + sweep value: whose task noise it reads), ``choice`` (the
    row of its (set, learner)'s choice uniforms; references read learner 0's and never use
    them), ``policy`` (0: learn, p + 1: reference p) and ``row`` (its table row; references read
    row 0 and store nothing). Divisions are by constants, lanes are never negative.
    """
    div = jax.lax.div
    is_learner = lane < n_l
    set_l = div(lane, n_learners)
    r_l = lane - set_l * n_learners
    if n_refs:
        j = jnp.maximum(lane - n_l, 0)
        set_r = div(j, n_refs)
        set_sweep = jnp.where(is_learner, set_l, set_r)
        policy = jnp.where(is_learner, 0, j - set_r * n_refs + 1)
    else:
        set_sweep, policy = set_l, jnp.zeros_like(lane)
    set_ = set_sweep if n_sweep == 1 else div(set_sweep, n_sweep)
    return {
        "set_sweep": set_sweep,
        "choice": set_ * n_learners + jnp.where(is_learner, r_l, 0),
        "policy": policy,
        "row": jnp.where(is_learner, lane, 0),
    }


@functools.cache
def _register_triton_lowering():
    """Import Pallas' Triton lowering rule before the kernel is lowered.

    Pallas' GPU lowering looks for a rule registered for the kernel's compiler params, and
    finding none (the Triton rule registers itself only when its module is imported), imports
    the Mosaic GPU backend first to ask whether it is the one to use, imports of a backend this
    kernel never uses. The module is private, so a JAX without it simply takes the slow way.
    """
    with contextlib.suppress(ImportError):
        import jax._src.pallas.triton.pallas_call_registration  # noqa: F401
    _name_triton_dialect_module()


def _name_triton_dialect_module():
    """Put JAX's Triton dialect module where MLIR's Python bindings look for the module of the
    ``tt`` dialect, if nothing holds that name.

    Each time the lowering casts a value of a Triton type, the bindings try to import the
    dialect's module under ``jaxlib.mlir.dialects`` and two Mosaic prefixes, and remember only
    a success, so every cast repeats the failed imports. With the name held, the first try
    succeeds and the bindings keep the module; the lowered IR is the same (a test checks that
    lowering a kernel tries no missing module).
    """
    with contextlib.suppress(ImportError):
        from jax._src.lib.triton import dialect

        sys.modules.setdefault("jaxlib.mlir.dialects.tt", dialect)


def preload() -> None:
    """Import Pallas and its Triton lowering now instead of in the first kernel's trace: the CLI
    calls it on its backend thread once the backend is a GPU, while the command's own imports
    go on."""
    from jax.experimental import pallas  # noqa: F401
    from jax.experimental.pallas import triton  # noqa: F401

    _register_triton_lowering()


def num_warps(block: int) -> int:
    """The warps of a GPU program of ``block`` runs: one lane per thread (128 runs: 4 warps)."""
    return max(1, block // 32)


def _pallas_call(kernel, n_prog, out_shape, aliases, interpret, block):
    from jax.experimental import pallas as pl

    kwargs = {}
    if not interpret:
        from jax.experimental.pallas import triton as pl_triton

        _register_triton_lowering()

        kwargs["compiler_params"] = pl_triton.CompilerParams(
            num_warps=num_warps(block),
            num_stages=1,  # nothing to pipeline
        )
    return pl.pallas_call(
        kernel,
        grid=(n_prog,),
        out_shape=out_shape,
        input_output_aliases=aliases,
        interpret=interpret,
        **kwargs,
    )


def _rounded(x, all_ones):
    """``x``, rounded to float32 before anything adds it to a table value.

    The XLA path adds each TD increment (a learning rate times the TD error) to its table in a
    scatter, after the product is rounded; a compiler that sees ``v + rate * error`` in one loop
    body contracts it into one FMA (XLA's CPU backend always allows that), which rounds once
    instead of twice and lets the two paths drift apart by an ulp, then by a flipped near-tie.
    Passing the product's bits through an AND with ``all_ones``, a run-time value the compiler
    cannot see is all ones, keeps the product rounded on its own.
    """
    bits = jax.lax.bitcast_convert_type(x, jnp.int32) & all_ones
    return jax.lax.bitcast_convert_type(bits, jnp.float32)


def _store(ref, index, value, mask):
    """``ref[index] = value`` in the lanes where ``mask`` is set (the others store nothing)."""
    from jax.experimental.pallas import triton as pl_triton

    pl_triton.store(ref.at[index], value, mask=mask)


class _Refs(NamedTuple):
    """The kernel's inputs and outputs, by role (the order of ``PallasChunk.kernel_fn``'s call)."""

    n_valid: Any
    lp: Any
    tp: list
    reset: list
    step: list
    u: Any
    tables: list
    succ: Any
    finite: Any
    ret: Any


def _split_refs(refs, spec: _Spec) -> _Refs:
    refs, k = list(refs), spec.layers.n_layers
    ends = list(itertools.accumulate([1, 1, spec.n_tp, spec.n_reset, spec.n_step, 1, k, k, 1, 1]))
    parts = [refs[a:b] for a, b in itertools.pairwise([0, *ends])]
    n_valid, lp, tp, reset, step, u, _, tables, succ, finite = parts
    ret = refs[ends[-1]] if spec.record_returns else None
    return _Refs(n_valid[0], lp[0], tp, reset, step, u[0], tables, succ[0], finite[0], ret)


def _typed(values, dtypes):
    """Kernel values (bools travel as int32) back in their own dtypes."""
    return [
        v != 0 if dt == jnp.bool_ else v.astype(dt) for v, dt in zip(values, dtypes, strict=True)
    ]


class _Lanes(NamedTuple):
    """What the kernel's lanes of one GPU program run (see :func:`_lane_roles`)."""

    lane: Any  # int32 [block], this program's lanes
    run: Any  # the run each lane computes (padding lanes: the last run's, storing nothing)
    noise: Any  # the row of its (set, sweep value)'s task noise
    choice: Any  # the row of its (set, learner)'s choice uniforms
    policy: Any  # 0: learn, p + 1: reference p
    row: Any  # its table row
    learns: Any  # bool [block]: it owns a table row and stores to it


def _lanes_of(spec: _Spec) -> _Lanes:
    from jax.experimental import pallas as pl

    lane = pl.program_id(0) * spec.block + jnp.arange(spec.block, dtype=jnp.int32)
    run = jnp.minimum(lane, spec.n - 1)
    roles = spec.roles(run)
    policy = roles["policy"]
    learns = (lane < spec.n) & (policy == 0)
    return _Lanes(lane, run, roles["set_sweep"], roles["choice"], policy, roles["row"], learns)


def _lane_access(spec: _Spec, refs: _Refs, lanes: _Lanes, tp, all_ones) -> algorithm.Access:
    """The :class:`jaxattn.core.algorithm.Access` of the kernel: every lane one run, its table
    row read by pointer loads and its update stored in place."""
    task, layers, block = spec.task, spec.layers, spec.block
    n_actions = layers.n_actions
    refs_fns = tuple(task.references.values())

    def on_lanes(x):
        return jnp.broadcast_to(jnp.asarray(x), (block,))

    def read(tables, cells):
        del tables
        return [
            [t[lanes.row, c * n_actions + a] for a in range(n_actions)]
            for t, c in zip(refs.tables, cells, strict=True)
        ]

    def write(tables, pend, inc, mask):  # stores the carried value plus its increment
        for t, c, v, x in zip(refs.tables, pend.cells, pend.vals, inc, strict=True):
            _store(t, (lanes.row, c * n_actions + pend.action), v + x, lanes.learns & mask)
        return tables

    def actions(a, state, running, dec):
        for p, fn in enumerate(refs_fns):
            a = jnp.where(lanes.policy == p + 1, on_lanes(fn(state, tp)), a)
        return a, running

    def task_step(state, a, z):
        state, r, done, success = task.step_from_noise(state, a, z, tp)
        state = jax.tree.map(on_lanes, state)
        return state, on_lanes(r).astype(jnp.float32), on_lanes(done), on_lanes(success)

    return algorithm.Access(
        cells=lambda state: prefix_cells(layers.mesh, task.features(state, tp), layers.dims),
        read=read,
        write=write,
        rounded=lambda x: _rounded(x, all_ones),
        learners=lambda x: x,
        actions=actions,
        task_step=task_step,
    )


def _kernel(*refs, spec: _Spec):
    task, layers, block = spec.task, spec.layers, spec.block
    k_layers, n_steps = layers.n_layers, task.max_steps
    refs = _split_refs(refs, spec)
    lanes = _lanes_of(spec)
    run = lanes.run
    n_valid = refs.n_valid[0]
    # all ones, from a run-time value the compiler cannot see is never negative (_rounded)
    all_ones = jnp.where(n_valid >= 0, jnp.int32(-1), jnp.int32(0))
    lp = LearnerParams(
        alpha=tuple(refs.lp[k, run] for k in range(k_layers)),
        lam=tuple(refs.lp[k_layers + k, run] for k in range(k_layers)),
        epsilon=refs.lp[2 * k_layers, run],
        gamma=refs.lp[2 * k_layers + 1, run],
        bias=refs.lp[2 * k_layers + 2, run],
    )
    tp_values = [r[0] if spec.tp_scalar else r[run] for r in refs.tp]
    tp = spec.tp[0].unflatten(_typed(tp_values, spec.tp[1]))
    access = _lane_access(spec, refs, lanes, tp, all_ones)

    def at(ref, rows, i):  # the draws of trial or step i of the lanes' own rows of ref
        return ref[rows, i] if spec.lanes_major else ref[i, rows]

    def step_draws(i):  # step i of the chunk (trial i // max_steps): the choice uniform and
        # the task's step noise; the draws of steps are [trials * max_steps, lanes] (or .T)
        return at(refs.u, lanes.choice, i), tuple(at(r, lanes.noise, i) for r in refs.step)

    def reset_draws(t):  # trial t's reset noise
        return tuple(at(r, lanes.noise, t) for r in refs.reset)

    last_step = spec.trials * n_steps - 1

    # The draws are loaded one step (and one trial) ahead and carried into the loop: their
    # loads do not depend on the state, so issued a step early their latency overlaps the whole
    # step instead of adding to its chain of dependent loads (the table gathers). A trial's last
    # step loads the next trial's first.
    def trial_body(t, drawn):
        if spec.prefetch:
            ahead = reset_draws(jnp.minimum(t + 1, spec.trials - 1))
        else:  # each trial's and step's draws loaded where they are used
            drawn = (reset_draws(t), step_draws(t * n_steps))
        reset_raw, first = drawn
        valid = t < n_valid
        reset = spec.reset[0].unflatten(_typed(list(reset_raw), spec.reset[1]))
        state = jax.tree.map(
            lambda x: jnp.broadcast_to(x, (block,)), task.reset_from_noise(reset, tp)
        )
        carry = algorithm.start(None, state, block, block, k_layers)

        def step_body(k, carry_drawn):
            carry, drawn = carry_drawn
            if spec.prefetch:
                next_draws = step_draws(jnp.minimum(t * n_steps + k + 1, last_step))
            else:
                drawn = next_draws = step_draws(t * n_steps + k)
            u, z_raw = drawn
            z = spec.step[0].unflatten(_typed(list(z_raw), spec.step[1]))
            return algorithm.step(access, lp, valid, carry, u, z), next_draws

        carry, first = jax.lax.fori_loop(0, n_steps, step_body, (carry, first))
        _, finite = algorithm.finish(access, lp, valid, carry)
        refs.succ[t, lanes.lane] = carry.succ.astype(jnp.int32)
        refs.finite[t, lanes.lane] = (finite | (lanes.policy != 0)).astype(jnp.int32)
        if refs.ret is not None:
            refs.ret[t, lanes.lane] = carry.ret
        return (ahead, first) if spec.prefetch else drawn

    jax.lax.fori_loop(0, spec.trials, trial_body, (reset_draws(0), step_draws(0)))
