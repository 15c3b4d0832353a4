"""Source code generation for :mod:`etc_gym.evaluation.fast_events`: scipy's DOP853 step, its
dense output and ``select_initial_step`` as straight-line Python on floats for one plant, with
the plant's vector field inlined at every stage.

Every ``generate_*`` function appends lines to a list; :mod:`etc_gym.evaluation.fast_events`
compiles them with the plant's kernel source (``math`` functions for numpy's,
:func:`etc_gym.plants.codegen.float_function`).
"""

from __future__ import annotations

import ast
import copy
from typing import Any

import numpy as np

__all__ = [
    "linear_combination_source",
    "euclidean_norm_source",
    "generate_initial_step",
    "dense_output_lines",
    "vector_field_definition",
    "inline_vector_field",
    "solver_manifold_name",
    "vector_field_call",
    "generate_dop853",
    "generate_dop853_dense_output",
]


def linear_combination_source(coefs: list[float], names: list[str]) -> str:
    """``sum_j coefs[j] * names[j]`` as source, zero terms left out (``0.0`` if all are zero)."""
    terms = [f"{c!r}*{v}" for c, v in zip(coefs, names) if c != 0.0]
    return " + ".join(terms) if terms else "0.0"


def euclidean_norm_source(names: list[str]) -> str:
    """The Euclidean norm of the named values as source, with the solver's ``_sqrt`` (``abs`` for one value)."""
    if len(names) == 1:
        return f"abs({names[0]})"
    return "_sqrt(" + " + ".join(f"{v}*{v}" for v in names) + ")"


def generate_initial_step(lines: list[str], n: int, closed: bool) -> None:
    """scipy's ``select_initial_step`` (``max_step = inf``) as straight-line code; ``p = 1/(order+1)``."""
    m = n + 1
    tag = "cl" if closed else "held"
    lines.append(f"def _init_{tag}(X, F0, U, interval, rtol, atol, p):")
    lines.append("    if interval == 0.0:")
    lines.append("        return 0.0")
    lines.append(f"    {', '.join(f'X{i}' for i in range(m))}, = X")
    lines.append(f"    {', '.join(f'F{i}' for i in range(m))}, = F0")
    for i in range(m):
        lines.append(f"    c{i} = atol + abs(X{i})*rtol")
    lines.append(f"    d0 = _sqrt(({' + '.join(f'(X{i}/c{i})**2' for i in range(m))})/{float(m)!r})")
    lines.append(f"    d1 = _sqrt(({' + '.join(f'(F{i}/c{i})**2' for i in range(m))})/{float(m)!r})")
    lines.append("    h0 = 1e-6 if (d0 < 1e-5 or d1 < 1e-5) else 0.01*d0/d1")
    lines.append("    if h0 > interval:")
    lines.append("        h0 = interval")
    ys = [f"Y{i}" for i in range(n)]
    for i in range(n):
        lines.append(f"    Y{i} = X{i} + h0*F{i}")
    lines.append(f"    {', '.join(f'G{i}' for i in range(n))}, = {vector_field_call(ys, closed)}")
    lines.append(f"    G{n} = {' + '.join(f'{v}*{v}' for v in ys)}")
    lines.append(f"    d2 = _sqrt(({' + '.join(f'((G{i} - F{i})/c{i})**2' for i in range(m))})/{float(m)!r})/h0")
    lines.append("    if d1 <= 1e-15 and d2 <= 1e-15:")
    lines.append("        h1 = max(1e-6, h0*1e-3)")
    lines.append("    else:")
    lines.append("        h1 = (0.01/max(d1, d2))**p")
    lines.append("    return min(100*h0, h1, interval)")
    lines.append("")


def dense_output_lines(n: int) -> list[str]:
    """Lines setting ``x0..`` to the dense output at ``th`` (as ``_interp_x``)."""
    out = ["    th1 = 1 - th"]
    for i in range(n):
        b = 7 * i
        out.append(
            f"    x{i} = ((((((F[{b + 6}]*th + F[{b + 5}])*th1 + F[{b + 4}])*th + F[{b + 3}])*th1 + F[{b + 2}])*th"
            f" + F[{b + 1}])*th1 + F[{b}])*th + X[{i}]"
        )
    return out


def vector_field_definition(plant: Any) -> Any:
    """The AST of the plant's generated ``_f`` (straight-line code), or None."""
    src = plant.kernels.scalar_source()
    try:
        tree = ast.parse("\n".join(src.lines))
    except SyntaxError:
        return None
    for node in tree.body:
        if isinstance(node, ast.FunctionDef) and node.name == "_f":
            body = node.body
            ok = (
                all(
                    isinstance(st, ast.Assign) and len(st.targets) == 1 and isinstance(st.targets[0], ast.Name)
                    for st in body[:-1]
                )
                and isinstance(body[-1], ast.Return)
                and isinstance(body[-1].value, ast.Tuple)
            )
            return node if ok else None
    return None


def inline_vector_field(lines: list[str], fdef: Any, n: int) -> list[str]:
    """Replace the lines ``K.., = _f(a.., *U)`` / ``_f(a.., *_control(a..))`` by the body of ``_f``
    (temporaries renamed per site): saves a call and a tuple per stage."""
    params = [a.arg for a in fdef.args.args]
    mu = len(params) - n
    held_u = [f"U_{j}" for j in range(mu)]
    out: list[str] = []
    site = 0

    class Rename(ast.NodeTransformer):
        def __init__(self, mapping: dict[str, str]) -> None:
            self.mapping = mapping

        def visit_Name(self, node: ast.Name) -> ast.Name:
            return ast.copy_location(ast.Name(id=self.mapping.get(node.id, node.id), ctx=node.ctx), node)

    for line in lines:
        stripped = line.strip()
        if line.startswith("def ") and "_held(" in line and mu:
            out.append(line)
            out.append(f"    {', '.join(held_u)}, = U")
            continue
        if "= _f(" not in stripped or stripped.startswith("return"):
            out.append(line)
            continue
        node: Any = ast.parse(stripped).body[0]
        call = node.value
        targets = [e.id for e in node.targets[0].elts]
        xargs = [ast.unparse(a) for a in call.args[:-1]]
        star = call.args[-1].value
        indent = line[: len(line) - len(line.lstrip())]
        site += 1
        if isinstance(star, ast.Name):
            uargs = held_u
        else:
            uargs = [f"_u{j}_{site}" for j in range(mu)]
            out.append(f"{indent}{', '.join(uargs)}, = {ast.unparse(star)}")
        mapping = dict(zip(params, xargs + uargs))
        body = copy.deepcopy(fdef.body)
        for st in body[:-1]:
            mapping[st.targets[0].id] = f"{st.targets[0].id}_{site}"
        body = [Rename(mapping).visit(st) for st in body]
        for st in body[:-1]:
            out.append(indent + ast.unparse(st))
        out.append(f"{indent}{', '.join(targets)}, = {ast.unparse(body[-1].value)}")
    return out


def solver_manifold_name(order: Any) -> str:
    """The solver's name of the manifold function of ``order`` (None: the exact manifold)."""
    return "_h_exact" if order is None else f"_h_{int(order)}"


def vector_field_call(args: list[str], closed: bool) -> str:
    """The call of ``_f`` at the states ``args``: under ``_control`` (``closed``) or the held input ``U``."""
    if closed:
        return f"_f({', '.join(args)}, *_control({', '.join(args)}))"
    return f"_f({', '.join(args)}, *U)"


def _stage_lines(lines: list[str], n: int, closed: bool, s: int, coefs: list[float]) -> None:
    """Stage ``s`` (0-based): ``K_s = f(X + (sum_j a_j K_j) h)`` with ``|x|^2`` as last component."""
    for i in range(n):  # the cost state J does not enter f: its stage value is not needed
        comb = " + ".join(f"{c!r}*K{j}_{i}" for j, c in enumerate(coefs) if c != 0.0) or "0.0"
        lines.append(f"    a{i} = X{i} + ({comb})*h")
    ax = [f"a{i}" for i in range(n)]
    lines.append(f"    {', '.join(f'K{s}_{i}' for i in range(n))}, = {vector_field_call(ax, closed)}")
    lines.append(f"    K{s}_{n} = {' + '.join(f'{v}*{v}' for v in ax)}")


def _dop853_coefficients() -> Any:
    from scipy.integrate._ivp import dop853_coefficients as d  # the tableau only (data)

    return d


def generate_dop853(lines: list[str], n: int, closed: bool) -> None:
    """DOP853 step as scipy's: returns ``err, Y, f(Y), K`` (the 13 stages, flat, for the dense output)."""
    d = _dop853_coefficients()
    m = n + 1
    ns = d.N_STAGES
    A, B, E3, E5, D, C = (np.asarray(v, dtype=float) for v in (d.A, d.B, d.E3, d.E5, d.D, d.C))
    tag = "cl" if closed else "held"
    X = [f"X{i}" for i in range(m)]
    lines.append(f"def _step_{tag}(h, X, K0, U, rtol, atol):")
    lines.append(f"    {', '.join(X)}, = X")
    lines.append(f"    {', '.join(f'K0_{i}' for i in range(m))}, = K0")
    for s in range(1, ns):
        _stage_lines(lines, n, closed, s, A[s, :s].tolist())
    for i in range(m):
        comb = " + ".join(f"{c!r}*K{j}_{i}" for j, c in enumerate(B.tolist()) if c != 0.0)
        lines.append(f"    Y{i} = X{i} + h*({comb})")
    ys = [f"Y{i}" for i in range(n)]
    lines.append(f"    {', '.join(f'K{ns}_{i}' for i in range(n))}, = {vector_field_call(ys, closed)}")
    lines.append(f"    K{ns}_{n} = {' + '.join(f'{v}*{v}' for v in ys)}")
    for i in range(m):
        lines.append(f"    sc = abs(X{i})")
        lines.append(f"    sy = abs(Y{i})")
        lines.append("    if sy > sc:")
        lines.append("        sc = sy")
        lines.append("    sc = atol + sc*rtol")
        for tagE, E in (("e5", E5), ("e3", E3)):
            comb = " + ".join(f"{c!r}*K{j}_{i}" for j, c in enumerate(E.tolist()) if c != 0.0)
            lines.append(f"    {tagE}_{i} = ({comb})/sc")
    lines.append(f"    s5 = {' + '.join(f'e5_{i}*e5_{i}' for i in range(m))}")
    lines.append(f"    s3 = {' + '.join(f'e3_{i}*e3_{i}' for i in range(m))}")
    lines.append("    if s5 == 0.0 and s3 == 0.0:")
    lines.append("        err = 0.0")
    lines.append("    else:")
    lines.append(f"        err = abs(h)*s5/_sqrt((s5 + 0.01*s3)*{float(m)!r})")
    kflat = ", ".join(f"K{s}_{i}" for s in range(ns + 1) for i in range(m))
    lines.append(
        f"    return err, ({', '.join(f'Y{i}' for i in range(m))},), "
        f"({', '.join(f'K{ns}_{i}' for i in range(m))},), ({kflat},)"
    )
    lines.append("")
    # dense output: three extra stages and the 7 interpolation rows F (scipy's Dop853DenseOutput)
    lines.append(f"def _dense_{tag}(h, X, Y, K, U):")
    lines.append(f"    {', '.join(X)}, = X")
    lines.append(f"    {', '.join(f'K{s}_{i}' for s in range(ns + 1) for i in range(m))}, = K")
    for s in range(ns + 1, d.N_STAGES_EXTENDED):
        _stage_lines(lines, n, closed, s, A[s, :s].tolist())
    outs = []
    for i in range(m):
        lines.append(f"    F0_{i} = Y[{i}] - X{i}")
        lines.append(f"    F1_{i} = h*K0_{i} - F0_{i}")
        lines.append(f"    F2_{i} = 2*F0_{i} - h*(K{ns}_{i} + K0_{i})")
        for r in range(D.shape[0]):
            comb = " + ".join(f"{c!r}*K{j}_{i}" for j, c in enumerate(D[r].tolist()) if c != 0.0)
            lines.append(f"    F{3 + r}_{i} = h*({comb})")
        outs += [f"F{r}_{i}" for r in range(d.INTERPOLATOR_POWER)]
    lines.append(f"    return ({', '.join(outs)},)")
    lines.append("")


def generate_dop853_dense_output(lines: list[str], n: int) -> None:
    """scipy's ``Dop853DenseOutput``: Horner in ``x`` and ``1 - x`` alternately over ``F6 .. F0``."""
    for name, count in (("_interp", n + 1), ("_interp_x", n)):
        lines.append(f"def {name}(x, h, X, F):")
        lines.append("    x1 = 1 - x")
        outs = []
        for i in range(count):
            b = 7 * i
            outs.append(
                f"((((((F[{b + 6}]*x + F[{b + 5}])*x1 + F[{b + 4}])*x + F[{b + 3}])*x1 + F[{b + 2}])*x"
                f" + F[{b + 1}])*x1 + F[{b}])*x + X[{i}]"
            )
        lines.append(f"    return ({', '.join(outs)},)")
        lines.append("")
