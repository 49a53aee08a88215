"""Factored transition messages: variable elimination over the spec's parent sets, never a dense K x K matrix.

The predict step  a'(z') = sum_z a(z) prod_v T_v(z'_v | z_pa(v))  (and its transpose for backward messages,
and its (max, +) form for Viterbi) is a tensor-network contraction. A `Plan` fixes, once per spec, the order
in which the summed axes are eliminated and which CPT factors join at each stage; consecutive stages may be
fused into one larger contraction (a Kronecker block, e.g. R (x) D per Q for the qsrnet preset), which runs
faster on CPU than several tiny ones. Axis names: "p<v>" = variable v at t, "n<v>" = variable v at t+1.
"""

from __future__ import annotations

import math
import string
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from ..spec import ModelSpec

FUSE_FACTOR_BUDGET = 64  # a fused stage's factor may hold at most this many times K entries
FUSE_COST_RATIO = 3.0    # ... and cost at most this many times the stages it replaces


@dataclass(frozen=True)
class Stage:
    eliminate: tuple[str, ...]  # axes summed (or maxed) out in this stage
    factors: tuple[int, ...]    # CPT indices multiplied in at this stage
    factor_axes: tuple[str, ...]  # axes of the stage's combined factor
    result_axes: tuple[str, ...]  # axes of the message after the stage (batch axis excluded)


@dataclass(frozen=True)
class Plan:
    state_axes: tuple[str, ...]
    out_axes: tuple[str, ...]
    stages: tuple[Stage, ...]
    sizes: tuple[tuple[str, int], ...]

    def size(self, axis: str) -> int:
        return dict(self.sizes)[axis]

    def operand_sizes(self) -> tuple[int, ...]:
        """Per stage, the values per sequence of its operand: the product of the sizes of the axes it holds
        (the message's and its factor's), what a sum-product stage multiplies and adds once each and what
        the max-product materialises."""
        sizes = dict(self.sizes)
        out = []
        state = set(self.state_axes)
        for st in self.stages:
            out.append(math.prod(sizes[a] for a in state | set(st.factor_axes)))
            state = set(st.result_axes)
        return tuple(out)

    def cost(self) -> int:
        """Multiply-adds per sequence and step."""
        return sum(self.operand_sizes())


def factor_axes(spec: ModelSpec, v: int) -> tuple[str, ...]:
    var = spec.variables[v]
    return tuple(f"p{spec.index(p)}" for p in var.parents) + (f"n{v}",)


def make_plan(spec: ModelSpec, direction: str, fuse: bool = True) -> Plan:
    """The elimination order of least cost (`elimination_order`), then fusion of neighbouring stages.

    direction "forward": message over z_t -> message over z_{t+1}; "backward": the transpose.
    """
    nvar = len(spec.variables)
    sizes = {f"p{v}": n for v, n in enumerate(spec.sizes)} | {f"n{v}": n for v, n in enumerate(spec.sizes)}
    prev = tuple(f"p{v}" for v in range(nvar))
    nxt = tuple(f"n{v}" for v in range(nvar))
    state_axes, out_axes = (prev, nxt) if direction == "forward" else (nxt, prev)
    f_axes = {v: factor_axes(spec, v) for v in range(nvar)}
    stages, remaining, state = _eliminate(state_axes, elimination_order(state_axes, f_axes, sizes), f_axes)
    if remaining:  # factors touching no state axis (variables without parents, forward direction)
        fs = tuple(sorted(remaining))
        fa = _union([], [f_axes[v] for v in fs])
        state = _union(state, [fa])
        stages.append(Stage((), fs, tuple(fa), tuple(state)))
    plan = Plan(state_axes, out_axes, tuple(stages), tuple(sorted(sizes.items())))
    return _fuse(plan, spec.num_states) if fuse else plan


def _stage(state, remaining, a, f_axes) -> tuple[tuple[int, ...], list[str], list[str]]:
    """Summing axis `a` out of a message over `state`: the factors it joins (those of `remaining` that hold a),
    the axes of that product (its cost is the product of their sizes) and the message's axes after it."""
    fs = tuple(sorted(v for v in remaining if a in f_axes[v]))
    union = _union(state, [f_axes[v] for v in fs])
    return fs, union, [x for x in union if x != a]


def _eliminate(state_axes, order, f_axes) -> tuple[list[Stage], set[int], list[str]]:
    """Variable elimination in `order`: each stage sums one axis out, joining every factor not yet used that
    holds it. Returns the stages, the factors left unused and the message's axes after the last stage."""
    remaining = set(f_axes)
    state = list(state_axes)
    stages = []
    for a in order:
        fs, _, state = _stage(state, remaining, a, f_axes)
        remaining -= set(fs)
        stages.append(Stage((a,), fs, tuple(_union([], [f_axes[v] for v in fs])), tuple(state)))
    return stages, remaining, state


def _order_cost(state_axes, order, f_axes, sizes) -> int:
    """Multiply-adds per sequence and step of eliminating in `order` (before fusion)."""
    stages, _, _ = _eliminate(state_axes, order, f_axes)
    total, state = 0, set(state_axes)
    for st in stages:
        total += math.prod(sizes[x] for x in state | set(st.factor_axes))
        state = set(st.result_axes)
    return total


EXACT_ORDER_AXES = 12  # elimination_order searches every subset up to this many state axes (2^n n steps)


def elimination_order(state_axes, f_axes, sizes) -> tuple[str, ...]:
    """The order of summing out the message's state axes with the fewest multiply-adds (exact).

    state_axes: the message's axis names; f_axes: {variable: its CPT's axis names}; sizes: {axis: size}.
    Dynamic programming over the sets of axes already summed (the message's axes after summing a set do not
    depend on the order within it); the greedy order (cheapest stage first) when it is as cheap, and beyond
    EXACT_ORDER_AXES axes.
    Greedy alone can be 9x off: in the backward message of R' | R, Q, C; C' | C, R; Q' | Q; D' | D, Q summing
    C' first (the cheapest stage) leaves R' to be summed beside Q and Q'."""
    def next_cost(order, a) -> int:  # the cost of summing `a` after `order`
        _, remaining, state = _eliminate(state_axes, order, f_axes)
        return math.prod(sizes[x] for x in _stage(state, remaining, a, f_axes)[1])

    greedy: tuple[str, ...] = ()
    while len(greedy) < len(state_axes):  # myopic: the cheapest next stage, the first of them as listed
        todo = [a for a in state_axes if a not in greedy]
        costs = [next_cost(greedy, a) for a in todo]
        greedy += (todo[costs.index(min(costs))],)
    n = len(state_axes)
    if n > EXACT_ORDER_AXES:
        return greedy
    best = {0: (0, ())}  # subset mask -> (least cost, the order reaching it)
    for mask in range(1 << n):  # every subset after all of its subsets (masks increase)
        if mask not in best:
            continue
        cost, order = best[mask]
        for i, a in enumerate(state_axes):
            if mask >> i & 1:
                continue
            step = cost + next_cost(order, a)
            nxt = mask | 1 << i
            if nxt not in best or step < best[nxt][0]:
                best[nxt] = (step, order + (a,))
    exact_cost, exact = best[(1 << n) - 1]
    return exact if exact_cost < _order_cost(state_axes, greedy, f_axes, sizes) else greedy


def _union(first, more) -> list[str]:
    out = list(first)
    for axes in more:
        out.extend(x for x in axes if x not in out)
    return out


def _fuse(plan: Plan, num_states: int) -> Plan:
    sizes = dict(plan.sizes)
    stages = list(plan.stages)
    changed = True
    while changed:
        changed = False
        state = list(plan.state_axes)
        for i in range(len(stages) - 1):
            a, b = stages[i], stages[i + 1]
            fa = _union(list(a.factor_axes), [b.factor_axes])
            fused_factor = math.prod(sizes[x] for x in fa)
            before = set(state)
            cost_a = math.prod(sizes[x] for x in before | set(a.factor_axes))
            cost_b = math.prod(sizes[x] for x in set(a.result_axes) | set(b.factor_axes))
            cost_f = math.prod(sizes[x] for x in before | set(fa))
            if a.eliminate and b.eliminate and fused_factor <= FUSE_FACTOR_BUDGET * num_states \
                    and cost_f <= FUSE_COST_RATIO * (cost_a + cost_b):
                elim = a.eliminate + b.eliminate
                result = [x for x in _union(state, [fa]) if x not in elim]
                stages[i:i + 2] = [Stage(elim, a.factors + b.factors, tuple(fa), tuple(result))]
                changed = True
                break
            state = list(a.result_axes)
    return Plan(plan.state_axes, plan.out_axes, tuple(stages), plan.sizes)


def stage_factors(plan: Plan, spec: ModelSpec, transitions: tuple, log: bool = False,
                  schedule: Schedule | None = None) -> tuple:
    """Per stage, the product (or, with log=True, the sum of logs) of its CPTs laid out on factor_axes,
    or, given a schedule, on the axis order that schedule's contraction wants (arranged once, outside scans)."""
    out = []
    letters = _letters(plan)
    for i, st in enumerate(plan.stages):
        if not st.factors:
            out.append(None)
            continue
        ops = [safe_log(transitions[v]) if log else transitions[v] for v in st.factors]
        if len(ops) == 1 and factor_axes(spec, st.factors[0]) == st.factor_axes:
            f = ops[0]
        elif log:
            f = 0.0
            for v, op in zip(st.factors, ops, strict=True):
                f = f + _expand(op, factor_axes(spec, v), st.factor_axes, plan)
        else:
            subs = ",".join("".join(letters[x] for x in factor_axes(spec, v)) for v in st.factors)
            f = jnp.einsum(f"{subs}->{''.join(letters[x] for x in st.factor_axes)}", *ops)
        if schedule is not None:
            order = schedule.stages[i].factor_order
            f = jnp.transpose(f, [st.factor_axes.index(x) for x in order])
        out.append(f)
    return tuple(out)


def _letters(plan: Plan) -> dict[str, str]:
    names = [a for a, _ in plan.sizes]
    return {a: string.ascii_letters[i + 1] for i, a in enumerate(names)}  # "a" is the batch letter


def _expand(x, axes, target, plan):
    """Transpose/broadcast x with named `axes` to the named `target` axes (size-1 for absent ones)."""
    perm = [axes.index(a) for a in target if a in axes]
    x = jnp.transpose(x, perm)
    shape = [plan.size(a) if a in axes else 1 for a in target]
    return x.reshape(shape)


@dataclass(frozen=True)
class StageLayout:
    x_first: bool                   # operand order of the stage's contraction
    factor_order: tuple[str, ...]   # axis order of the arranged factor
    out_layout: tuple[str, ...]     # axis order of the result ("a" = batch)


@dataclass(frozen=True)
class Schedule:
    """Axis layouts for one plan: the message enters as `carry` and leaves as `target` (both with "a").

    Each contraction's output keeps XLA's natural dot order (batch dims, lhs free, rhs free), so no
    transpose is needed when the layouts line up; `transposes` counts those that remain per step.
    """

    carry: tuple[str, ...]
    target: tuple[str, ...]
    stages: tuple[StageLayout | None, ...]
    transposes: int


def _stage_roles(layout, st: Stage):
    shared = [x for x in layout if x in st.factor_axes and x not in st.eliminate]
    contracted = [x for x in layout if x in st.eliminate]
    free = [x for x in layout if x not in shared and x not in contracted]
    new = [x for x in st.factor_axes if x not in layout and x not in st.eliminate]
    return shared, contracted, free, new


def _matmul_ready(layout, shared, contracted, free) -> bool:
    """x can enter a batched matmul without a copy: shared axes first, then two contiguous blocks."""
    k = len(shared)
    if set(layout[:k]) != set(shared):
        return False
    rest = list(layout[k:])
    return rest in (free + contracted, contracted + free) or not free or not contracted


def make_schedule(plan: Plan, carry: tuple[str, ...]) -> Schedule:
    """The cheapest operand orders for a given carry layout (all 2^stages choices are tried)."""
    rename = dict(zip(plan.state_axes, plan.out_axes, strict=True))
    target = tuple(rename.get(x, x) for x in carry)
    best = None
    n = len(plan.stages)
    for choice in range(2**n):
        layout = list(carry)
        stages, transposes = [], 0
        for i, st in enumerate(plan.stages):
            shared, contracted, free, new = _stage_roles(layout, st)
            if not st.factors:
                stages.append(None)
                layout = [x for x in layout if x not in st.eliminate]
                continue
            x_first = not (choice >> i) & 1
            if st.eliminate and not _matmul_ready(layout, shared, contracted, free):
                transposes += 1
            with_factor = [x for x in contracted if x in st.factor_axes]  # others are plain sums over x
            if x_first:
                order, out = shared + with_factor + new, shared + free + new
            else:
                order, out = shared + new + with_factor, shared + new + free
            stages.append(StageLayout(x_first, tuple(order), tuple(out)))
            layout = out
        missing = [x for x in target if x not in layout]
        if layout + missing != list(target):
            transposes += 1
        if best is None or transposes < best.transposes:
            best = Schedule(tuple(carry), target, tuple(stages), transposes)
    return best


def merged_einsum(subscripts: str, *operands):
    """jnp.einsum, with each run of axes that stays together (same order, adjacent) in every term holding it
    merged into one axis first: free reshapes of contiguous axes, the result reshaped back.

    The same contraction, but XLA sees a dot with one axis per role and operand, so its transposes (a vjp,
    as in the E-step, contracts over the batch) run as plain 2-D matmuls: measured 1.7x faster than the
    unmerged einsum's vjp for the qsrnet preset's predict step on CPU.
    """
    inputs, output = subscripts.split("->")
    terms = inputs.split(",") + [output]
    if "." in subscripts or any(len(set(t)) < len(t) for t in terms):
        return jnp.einsum(subscripts, *operands)  # ellipses and diagonals: nothing to merge safely
    size = {}
    for term, op in zip(terms[:-1], operands, strict=True):
        size.update(zip(term, op.shape, strict=True))
    letters = list(dict.fromkeys(c for t in terms for c in t))

    def follows(a: str, b: str) -> bool:  # b right after a in every term that holds either
        return all((a in t) == (b in t) and (a not in t or t.index(b) == t.index(a) + 1) for t in terms)

    runs = []
    for c in letters:
        if any(follows(p, c) for p in letters if p != c):
            continue  # inside a run: its head collects it
        run = [c]
        while nxt := [d for d in letters if d not in run and follows(run[-1], d)]:
            run.append(nxt[0])
        runs.append(run)
    if len(runs) == len(letters):
        return jnp.einsum(subscripts, *operands)
    head = {r[0]: (string.ascii_letters[i], math.prod(size[c] for c in r)) for i, r in enumerate(runs)}

    def short(t: str) -> str:
        return "".join(head[c][0] for c in t if c in head)

    ops = [op.reshape(tuple(head[c][1] for c in t if c in head)) for t, op in zip(terms[:-1], operands, strict=True)]
    y = jnp.einsum(",".join(short(t) for t in terms[:-1]) + "->" + short(output), *ops)
    return y.reshape(tuple(size[c] for c in output))


def sum_product(plan: Plan, schedule: Schedule, factors: tuple, message: jnp.ndarray) -> jnp.ndarray:
    """message laid out as schedule.carry -> the predicted message laid out as schedule.target.

    factors: from stage_factors(..., schedule=schedule).
    """
    letters = _letters(plan) | {"a": "a"}
    layout = list(schedule.carry)
    x = message
    for st, sl, f in zip(plan.stages, schedule.stages, factors, strict=True):
        if f is None:
            x = jnp.sum(x, axis=tuple(layout.index(a) for a in st.eliminate))
            layout = [a for a in layout if a not in st.eliminate]
            continue
        xs = "".join(letters[a] for a in layout)
        fs = "".join(letters[a] for a in sl.factor_order)
        out = "".join(letters[a] for a in sl.out_layout)
        x = merged_einsum(f"{xs},{fs}->{out}", x, f) if sl.x_first else merged_einsum(f"{fs},{xs}->{out}", f, x)
        layout = list(sl.out_layout)
    for a in schedule.target:  # an axis no factor touches: the message is constant along it
        if a not in layout:
            x = jnp.broadcast_to(x[..., None], x.shape + (plan.size(a),))
            layout.append(a)
    return jnp.transpose(x, [layout.index(a) for a in schedule.target])


def best_carry(forward: Plan, backward: Plan, nvar: int, batch_last: bool = False) -> tuple[int | str, ...]:
    """A layout of (batch "a", variables 0..V-1) that lets both directions run with fewest transposes.

    Returned in neutral tokens: "a" and variable indices; ties prefer the batch axis last (minor), where
    emissions land without a transpose and per-sequence reductions vectorise. batch_last: only layouts with
    the batch axis last (the fewest transposes among them).
    """
    import itertools

    best = None
    for perm in itertools.permutations(["a", *range(nvar)]):
        if batch_last and perm[-1] != "a":
            continue
        f = make_schedule(forward, tuple(x if x == "a" else f"p{x}" for x in perm))
        b = make_schedule(backward, tuple(x if x == "a" else f"n{x}" for x in perm))
        key = (f.transposes + b.transposes, -perm.index("a"))
        if best is None or key < best[0]:
            best = (key, perm)
    return best[1]


def _to_out_axes(x, axes, plan, batch_last: bool = False):
    """[B, *axes] -> [B, *out_axes] ([*axes, B] -> [*out_axes, B] with batch_last); an axis no factor touches
    is broadcast (the message is constant on it)."""
    for a in plan.out_axes:
        if a not in axes:
            if batch_last:
                x = jnp.broadcast_to(x[..., None, :], x.shape[:-1] + (plan.size(a),) + x.shape[-1:])
            else:
                x = jnp.broadcast_to(x[..., None], x.shape + (plan.size(a),))
            axes = list(axes) + [a]
    perm = [axes.index(a) for a in plan.out_axes]
    return jnp.transpose(x, perm + [len(axes)] if batch_last else [0] + [1 + i for i in perm])


def _stage_input(plan: Plan, st: Stage, f, x, axes, batch_last: bool = False):
    """One (sum or max, +) stage's operand: [B, *kept axes, eliminated] = x (+ the stage's log factor), the
    eliminated axes merged into one; [*kept axes, eliminated, B] with batch_last (x then [*axes, B])."""
    keep = list(st.result_axes)
    union = keep + list(st.eliminate)
    xb = _expand_batched(x, axes, union, plan, batch_last)
    if f is not None:
        factor = _expand(f, st.factor_axes, union, plan)
        xb = xb + (factor[..., None] if batch_last else factor[None])
    b, sizes = x.shape[-1 if batch_last else 0], tuple(plan.size(a) for a in union)
    if batch_last:
        return jnp.broadcast_to(xb, sizes + (b,)).reshape(sizes[:len(keep)] + (-1, b)), keep
    return jnp.broadcast_to(xb, (b,) + sizes).reshape((b,) + sizes[:len(keep)] + (-1,)), keep


def finite_max(x, axis, keepdims: bool = False):
    """max over `axis`, 0 where it is not finite (every term -inf): the shift a log-space sum takes out."""
    mx = jnp.max(x, axis=axis, keepdims=keepdims)
    return jnp.where(jnp.isfinite(mx), mx, 0.0)


def safe_logsumexp(x, axis):
    """log sum exp over `axis`, -inf where every term is -inf, with finite gradients there too (the double
    `where` keeps 0 * inf out of the backward pass)."""
    mx = jax.lax.stop_gradient(finite_max(x, axis, keepdims=True))
    s = jnp.sum(jnp.exp(x - mx), axis=axis, keepdims=True)
    pos = s > 0
    out = jnp.where(pos, jnp.log(jnp.where(pos, s, 1.0)) + mx, -jnp.inf)
    return jnp.squeeze(out, axis=axis)


def safe_log(x):
    """log x with -inf at exact zeros and a zero (not NaN) gradient there."""
    pos = x > 0
    return jnp.where(pos, jnp.log(jnp.where(pos, x, 1.0)), -jnp.inf)


def log_sum_product(plan: Plan, log_factors: tuple, log_message: jnp.ndarray) -> jnp.ndarray:
    """The predict step in log space: log_message [B, *state sizes] -> [B, *out sizes].

    Each stage is a log-sum-exp over its eliminated axes with the shift taken per output entry, so a state
    whose probability is far below float32's range keeps its exact (finite) log and is never lost.
    log_factors: from stage_factors(..., log=True).
    """
    axes = list(plan.state_axes)
    x = log_message
    for st, f in zip(plan.stages, log_factors, strict=True):
        flat, keep = _stage_input(plan, st, f, x, axes)
        x = safe_logsumexp(flat, axis=-1) if st.eliminate else flat.reshape(flat.shape[:-1])
        axes = keep
    return _to_out_axes(x, axes, plan)


def first_argmax(x, x_max, axis: int = -1):
    """The index of the first maximum of x along `axis`, given x_max = max(x, axis) (that axis removed).

    jnp.argmax's result, computed as min(where(x == x_max, index, n)): a plain reduction that XLA on CPU fuses
    with x's producer and vectorises, where argmax's (value, index) reduction is neither (measured: one
    Viterbi step of qsrnet() at B = 1000, 79 -> 16 ms). Clipped to n - 1 so that a NaN row still gives an
    index in range."""
    axis = axis % x.ndim
    n = x.shape[axis]
    index = jax.lax.broadcasted_iota(jnp.int32, x.shape, axis)
    return jnp.minimum(jnp.min(jnp.where(x == jnp.expand_dims(x_max, axis), index, n), axis=axis), n - 1)


def max_product(plan: Plan, log_factors: tuple, log_message: jnp.ndarray):
    """(max, +) predict, batch axis last: log_message [*state sizes, B] -> ([*out sizes, B], stage pointers).

    The stage pointers (one per stage, None where a stage eliminates nothing) hold, for each entry of the
    stage's result [*result axes, B], the index (C order over its eliminated axes) of the maximiser, in the
    smallest integer type that holds it; `previous_state` turns them into the maximising previous joint state
    of any out-state. Kept per stage, not composed into [K, B] joint indices here: a Viterbi backtrack needs one
    state per sequence and step, and the composition for all K states was a [B, K] gather per step (measured
    7 of 27 ms of a `qsrnet()` step at B = 1000), its int32 result 2-4x the memory of the stage pointers. The
    batch axis is last (minor) so that the max runs across rows of B contiguous values: 0.65x the time of
    the batch-major layout, whose maxima ran along the 25 or 27 values of the eliminated axes.
    """
    axes = list(plan.state_axes)
    x = log_message
    pointers = []
    for st, f in zip(plan.stages, log_factors, strict=True):
        flat, keep = _stage_input(plan, st, f, x, axes, batch_last=True)
        if st.eliminate:
            x = jnp.max(flat, axis=-2)
            n = flat.shape[-2]
            pointers.append(first_argmax(flat, x, axis=-2).astype(jnp.int8 if n <= 127 else jnp.int16 if n <= 32767
                                                                  else jnp.int32))
        else:
            pointers.append(None)
            x = flat.reshape(flat.shape[:-2] + flat.shape[-1:])
        axes = keep
    return _to_out_axes(x, axes, plan, batch_last=True), tuple(pointers)


def previous_state(plan: Plan, pointers: tuple, out_state: jnp.ndarray) -> jnp.ndarray:
    """The maximising previous joint state (C order over the state axes) of each joint out-state (C order over
    the out axes): out_state [B, ...] int -> [B, ...] int32, from `max_product`'s stage pointers of one step."""
    batch = out_state.shape[0]
    b_idx = jnp.arange(batch, dtype=jnp.int32).reshape((batch,) + (1,) * (out_state.ndim - 1))
    known, rest = {}, out_state.astype(jnp.int32)
    for a in reversed(plan.out_axes):
        known[a], rest = rest % plan.size(a), rest // plan.size(a)
    for st, ptr in zip(reversed(plan.stages), reversed(pointers), strict=True):
        if ptr is None:
            continue
        flat = ptr[tuple(known[a] for a in st.result_axes) + (b_idx,)].astype(jnp.int32)
        for a in reversed(st.eliminate):
            known[a], flat = flat % plan.size(a), flat // plan.size(a)
    joint = jnp.zeros_like(out_state, dtype=jnp.int32)
    for a in plan.state_axes:
        joint = joint * plan.size(a) + known[a]
    return joint


def _expand_batched(x, axes, target, plan, batch_last: bool = False):
    """x [B, *axes] ([*axes, B] with batch_last) -> the target axes in order, size 1 where x lacks one, the
    batch axis where it was."""
    order = [axes.index(a) for a in target if a in axes]
    shape = [plan.size(a) if a in axes else 1 for a in target]
    if batch_last:
        return jnp.transpose(x, order + [len(axes)]).reshape(shape + [x.shape[-1]])
    return jnp.transpose(x, [0] + [1 + i for i in order]).reshape([x.shape[0]] + shape)
