"""Generated sparse LU of CVODE's Newton matrix M = I - gamma J (issue 14, item 5).

The Jacobian's nonzero pattern is fixed at compile time, so the whole symbolic work of a sparse
LU factorisation can be done here, once: the pattern of M (J's and the diagonal), a fill-reducing
ordering, the filled pattern of L and U and the list of multiply-subtract operations that
factors M.  The C emitted from that list (templates/sparse_lu.c.j2) does only arithmetic: no
graph search, no pivot search, no index arithmetic at run time.

- **Ordering.** AMD (SuiteSparse's `amd_order`, through cffi in ABI mode, the library KLU itself
  links) on the pattern of M + M^T: the same ordering the runtime asks KLU for (the Jacobians of
  mechanical models are nearly structurally symmetric).  Without libamd a plain minimum-degree
  ordering in Python (`minimum_degree`) takes its place.
- **Static pivoting.** The pivots are M's diagonal, in that order.  M = I - gamma J is the identity
  for small gamma and the diagonal stays a usable pivot over most of a run, but not always, so the
  C checks each pivot against the column below it (threshold partial pivoting's test): u_jj is
  accepted only if it is finite, nonzero and |u_jj| >= tol * max_i |l_ij u_jj| (the column's
  entries before they are divided by it), tol the runtime's FBG_LU_PIVOT_TOLERANCE (1e-8; its
  comment in csrc/fbg_runtime.c says why not KLU's 1e-3).  A failing pivot stops the
  factorisation and the runtime factors that matrix with KLU instead (csrc/fbg_runtime.c,
  "Generated sparse LU"), so an answer never rests on an unstable pivot.
- **Two forms of the same operations.**  Straight-line C (one statement per operation, a comment
  per column) for small factorisations (STRAIGHT_LINE_MAX_OPS), else the column kernel: a loop
  over a compact schedule (static index arrays: the rows of each column of L and U).  Column j is
  scattered into a dense work vector, updated by the columns of L that its U entries name, each
  update one contiguous column of L (values and rows read in order), and gathered back: per
  multiply-add one 2-byte row index instead of the earlier op list's three 4-byte positions, the
  schedule 10 kB instead of 535 kB on the 3-D finger (bench/genlu.py measured both, and two kernels
  that were no faster: bench/results/genlu.md).
"""
from __future__ import annotations

import ctypes.util
from dataclasses import dataclass
from functools import lru_cache

# Above this many multiply-subtract operations the factorisation is emitted as a loop over index
# arrays instead of straight-line code (gcc's time and the code size grow with the operations;
# bench/results/genlu.md).
STRAIGHT_LINE_MAX_OPS = 2_000
# Above this many the generated LU is not emitted at all (the arrays alone would be megabytes);
# the model then has KLU only.
MAX_OPS = 3_000_000
PART_OPS = 2_000  # straight-line statements per C function (keeps each function small for gcc)


@dataclass(frozen=True)
class Column:
    """Step j of the factorisation, in pivot order: the updates of column j (each `lu[dst] -=
    lu[a] * lu[b]`), then its pivot lu[diag] (checked, and replaced by its inverse) and the
    positions of L's entries below it (scaled by that inverse)."""

    state: int  # the state whose diagonal entry is this pivot
    updates: tuple[tuple[int, int, int], ...]
    diag: int
    lower: tuple[int, ...]
    sources: tuple[int, ...] = ()  # for each update, the pivot k whose column of L it reads


@dataclass(frozen=True)
class LUPlan:
    """The symbolic factorisation of M's pattern and the operations of the numeric one."""

    n: int
    m_colptr: tuple[int, ...]  # M = I - gamma J: J's pattern plus the whole diagonal (CSC)
    m_rowind: tuple[int, ...]
    jac_to_m: tuple[int, ...] | None  # position in M of J's k-th nonzero; None: M's pattern is J's
    perm: tuple[int, ...]  # perm[k]: the state of the k-th pivot
    ordering: str  # "AMD" or "minimum degree (Python)"
    lu_nnz: int  # M's nonzeros (lu[0 .. m_nnz-1], in M's order) and then the fill-in
    columns: tuple[Column, ...]
    forward: tuple[tuple[int, tuple[tuple[int, int], ...]], ...]  # per pivot: (b index, ((b index, lu pos), ...))
    backward: tuple[tuple[int, int, tuple[tuple[int, int], ...]], ...]  # (b index, diag pos, ((b index, lu pos), ...))
    entries: tuple[tuple[int, int, int], ...] = ()  # (i, j, lu position) of L + U, in pivot numbering

    @property
    def n_values(self) -> int:
        """The doubles of the factors' buffer: straight-line, L + U in place of M (lu_nnz); the
        column kernel, L and U without the diagonal, the n inverse pivots and an n-vector of work."""
        return self.lu_nnz if self.straight_line else self.lu_nnz + self.n

    @property
    def m_nnz(self) -> int:
        return len(self.m_rowind)

    @property
    def ops(self) -> int:
        """Multiply-subtract operations of one factorisation."""
        return sum(len(c.updates) for c in self.columns)

    @property
    def solve_ops(self) -> int:
        return sum(len(t) for _, t in self.forward) + sum(len(t) for _, _, t in self.backward)

    @property
    def straight_line(self) -> bool:
        return self.ops <= STRAIGHT_LINE_MAX_OPS


# ------------------------------------------------------------------------------------------------
# ordering
# ------------------------------------------------------------------------------------------------
@lru_cache(maxsize=1)
def _amd():
    """SuiteSparse's AMD through cffi (ABI mode), or None where the library cannot be loaded."""
    import cffi
    ffi = cffi.FFI()
    ffi.cdef("int amd_order(int n, const int Ap[], const int Ai[], int P[], double Control[], double Info[]);"
             "void amd_defaults(double Control[]);")
    for name in ("libamd.so.3", "libamd.so.2", ctypes.util.find_library("amd")):
        if name:
            try:
                return ffi, ffi.dlopen(name)
            except OSError:
                continue
    return None


def amd_ordering(n: int, colptr, rowind) -> list[int] | None:
    """AMD's ordering of the pattern (CSC) + its transpose: perm[k] is the k-th pivot; None without libamd."""
    found = _amd()
    if found is None:
        return None
    ffi, lib = found
    perm = ffi.new("int[]", max(n, 1))
    control = ffi.new("double[5]")
    info = ffi.new("double[20]")
    lib.amd_defaults(control)
    rc = lib.amd_order(n, ffi.new("int[]", list(colptr)), ffi.new("int[]", list(rowind) or [0]), perm, control, info)
    if rc < 0:  # AMD_INVALID or AMD_OUT_OF_MEMORY: the pattern is ours and valid, so only memory
        return None
    return list(perm)[:n]


def minimum_degree(n: int, colptr, rowind) -> list[int]:
    """Minimum degree on the graph of the pattern + its transpose, eliminating exactly (each
    eliminated node's neighbours become a clique): the textbook algorithm AMD approximates, for
    machines without libamd.  Ties go to the lowest index, so the order is deterministic."""
    adjacent = [set() for _ in range(n)]
    for j in range(n):
        for k in range(colptr[j], colptr[j + 1]):
            i = rowind[k]
            if i != j:
                adjacent[i].add(j)
                adjacent[j].add(i)
    left = set(range(n))
    order = []
    while left:
        v = min(left, key=lambda u: (len(adjacent[u]), u))
        order.append(v)
        left.discard(v)
        neighbours = adjacent[v]
        for u in neighbours:
            adjacent[u].discard(v)
            adjacent[u].update(w for w in neighbours if w != u)
        adjacent[v] = set()
    return order


# ------------------------------------------------------------------------------------------------
# symbolic factorisation
# ------------------------------------------------------------------------------------------------
def newton_pattern(n: int, jac_rows, jac_cols):
    """M's CSC pattern (J's entries and the whole diagonal) and where J's k-th entry sits in it
    (None when J has its whole diagonal: then the two patterns are the same)."""
    jac = list(zip(jac_cols, jac_rows))  # (column, row), J's CSC order
    entries = sorted(set(jac) | {(i, i) for i in range(n)})
    colptr = [0] * (n + 1)
    for c, _ in entries:
        colptr[c + 1] += 1
    for j in range(n):
        colptr[j + 1] += colptr[j]
    rowind = [r for _, r in entries]
    if len(entries) == len(jac):
        return colptr, rowind, None
    where = {e: k for k, e in enumerate(entries)}
    return colptr, rowind, [where[e] for e in jac]


def plan(n: int, jac_rows, jac_cols, ordering: str = "amd") -> LUPlan | None:
    """The factorisation's operations for J's pattern (rows and columns of its nonzeros, in CSC
    order), or None when it would take more than MAX_OPS operations.  `ordering`: "amd" (the
    library, or minimum degree without it) or "minimum-degree"."""
    colptr, rowind, jac_to_m = newton_pattern(n, jac_rows, jac_cols)
    perm = amd_ordering(n, colptr, rowind) if ordering == "amd" else None
    name = "AMD"
    if perm is None:
        perm, name = minimum_degree(n, colptr, rowind), "minimum degree (Python)"
    step = [0] * n  # step[state] = its pivot number
    for k, s in enumerate(perm):
        step[s] = k
    position = {}  # (i, j) in pivot numbering -> index in lu
    rows = [set() for _ in range(n)]  # rows[i]: columns j with (i, j) in the filled pattern
    cols = [set() for _ in range(n)]  # cols[j]: rows i
    for j in range(n):
        for q in range(colptr[j], colptr[j + 1]):
            i, jj = step[rowind[q]], step[j]
            position[(i, jj)] = q
            rows[i].add(jj)
            cols[jj].add(i)
    ops = 0
    for k in range(n):  # right-looking symbolic elimination: the fill-in
        below = [i for i in cols[k] if i > k]
        right = [j for j in rows[k] if j > k]
        ops += len(below) * len(right)
        if ops > MAX_OPS:
            return None
        for i in below:
            new = [j for j in right if j not in rows[i]]
            rows[i].update(new)
            for j in new:
                cols[j].add(i)
    fill = len(position)
    for j in range(n):
        for i in sorted(cols[j]):
            if (i, j) not in position:
                position[(i, j)] = fill
                fill += 1
    lower = [sorted(i for i in cols[j] if i > j) for j in range(n)]
    columns = []
    for j in range(n):
        updates = []
        for k in sorted(i for i in cols[j] if i < j):  # left-looking: U(k, j) is final when used
            ukj = position[(k, j)]
            updates += [(position[(i, j)], position[(i, k)], ukj, k) for i in lower[k]]
        columns.append(Column(perm[j], tuple(u[:3] for u in updates), position[(j, j)],
                              tuple(position[(i, j)] for i in lower[j]), tuple(u[3] for u in updates)))
    forward = tuple((perm[j], tuple((perm[i], position[(i, j)]) for i in lower[j])) for j in range(n))
    backward = tuple((perm[j], position[(j, j)], tuple((perm[i], position[(i, j)]) for i in sorted(cols[j]) if i < j))
                     for j in reversed(range(n)))
    entries = tuple((i, j, position[(i, j)]) for j in range(n) for i in sorted(cols[j]))
    return LUPlan(n, tuple(colptr), tuple(rowind), None if jac_to_m is None else tuple(jac_to_m), tuple(perm),
                  name, fill, tuple(columns), forward, backward, entries)


# ------------------------------------------------------------------------------------------------
# the template's context
# ------------------------------------------------------------------------------------------------
def _factor_parts(lu: LUPlan, state_names) -> list[list[dict]]:
    """The columns of the straight-line factorisation, grouped into functions of about PART_OPS
    statements, each column with its comment and statements."""
    parts, current, size = [], [], 0
    for j, c in enumerate(lu.columns):
        lines = [f"lu[{d}] -= lu[{a}] * lu[{b}];" for d, a, b in c.updates]
        amax = " ".join(f"amax = fmax(amax, fabs(lu[{p}]));" for p in c.lower)
        lines.append(f"d = lu[{c.diag}]; amax = 0.0;{(' ' + amax) if amax else ''}")
        lines.append(f"if (!lu_pivot_ok(d, amax, tol)) return {j};")
        lines.append(f"d = 1.0 / d; lu[{c.diag}] = d;" + "".join(f" lu[{p}] *= d;" for p in c.lower))
        current.append({"comment": f"pivot {j}: x[{c.state}] {state_names[c.state]}, {len(c.updates)} updates, "
                                   f"{len(c.lower)} below the pivot", "lines": lines})
        size += len(lines)
        if size >= PART_OPS:
            parts.append(current)
            current, size = [], 0
    if current:
        parts.append(current)
    return parts


def template_context(lu: LUPlan | None, state_names) -> dict | None:
    """What templates/sparse_lu.c.j2 prints (None: no generated LU)."""
    if lu is None:
        return None
    context = {"n": lu.n, "m_nnz": lu.m_nnz, "lu_nnz": lu.lu_nnz, "n_values": lu.n_values, "ops": lu.ops, "solve_ops": lu.solve_ops,
               "ordering": lu.ordering, "straight_line": lu.straight_line,
               "m_colptr": list(lu.m_colptr), "m_rowind": list(lu.m_rowind),
               "jac_to_m": None if lu.jac_to_m is None else list(lu.jac_to_m)}
    if lu.straight_line:
        context["parts"] = _factor_parts(lu, state_names)
        context["forward"] = [{"comment": f"pivot {j}: x[{b}]", "lines": [f"b[{i}] -= lu[{p}] * b[{b}];" for i, p in t]}
                              for j, (b, t) in enumerate(lu.forward) if t]
        context["backward"] = [{"comment": f"pivot {lu.n - 1 - j}: x[{b}]",
                                "lines": [f"b[{b}] *= lu[{d}];"] + [f"b[{i}] -= lu[{p}] * b[{b}];" for i, p in t]}
                               for j, (b, d, t) in enumerate(lu.backward)]
        return context
    context.update(_column_context(lu))
    return context


def _column_context(lu: LUPlan) -> dict:
    """The column kernel's schedule (templates/sparse_lu.c.j2): L and U by columns in pivot order,
    their rows as states (the work vector and the solve's b are in state order, so neither M's
    scatter nor the solve needs a permutation), and the pivot number of each state (the
    factorisation finds the column of L that a U entry's row names)."""
    step = [0] * lu.n
    for k, state in enumerate(lu.perm):
        step[state] = k
    by_column = [[] for _ in range(lu.n)]
    for i, j, _ in lu.entries:
        by_column[j].append(i)
    l_start, l_row, u_start, u_row = [0], [], [0], []
    for j, rows in enumerate(by_column):
        u_row += [lu.perm[i] for i in rows if i < j]  # ascending pivot order: each U(k, j) final when used
        l_row += [lu.perm[i] for i in rows if i > j]
        u_start.append(len(u_row))
        l_start.append(len(l_row))
    return {"perm": list(lu.perm), "step": step, "l_start": l_start, "l_row": l_row or [0],
            "u_start": u_start, "u_row": u_row or [0], "l_nnz": len(l_row), "u_nnz": len(u_row),
            "index_type": "unsigned short" if lu.n <= 65_535 else "int"}
