"""Plant expressions from user input, without running Python: sympy objects, numbers, or safe strings.

Every expression of a plant description (:class:`~etc_gym.plants.spec.PlantSpec`'s
``vector_field`` and ``controller``, :func:`~etc_gym.plants.define.define_plant`'s ``gains``, the
values an ``exact_manifold`` returns) goes through :func:`to_expression`.  A sympy expression or
a number passes as it is.  A string is read by :func:`parse_expression`, a small parser on
Python's :mod:`ast` that evaluates nothing: it builds the sympy expression node by node from

* numbers (integers of at most :data:`MAX_INTEGER_DIGITS` digits, finite floats),
* names: the plant's own symbols (states, inputs, parameters), the constants ``pi`` and ``E``;
  any other name becomes a plain sympy ``Symbol`` of that name, which the plant's checks then
  refuse as an unknown symbol,
* ``+ - * / **`` and unary ``-`` / ``+``,
* calls of the functions in :data:`FUNCTIONS` (``sin``, ``exp``, ``atanh``, ``sqrt``, ...) with
  positional arguments only.

Anything else (attribute access, subscripts, keyword arguments, lambdas, comprehensions,
strings, comparisons, calls of other names) is refused with a :class:`PlantError` naming what
was found and what is allowed.  So is anything whose size would make the work on it unbounded,
each with a one-line refusal that names the limit, before any of that work:

* strings longer than :data:`MAX_EXPRESSION_LENGTH` characters, nested deeper than
  :data:`MAX_EXPRESSION_DEPTH` (a sum or product of many terms is one level: ``a + b + c``);
* calls nested more than :data:`MAX_CALL_DEPTH` deep (``tanh(tanh(tanh(tanh(tanh(y)))))``: sympy's
  automatic evaluation of nested functions costs about twice as much per level), or more than
  :data:`MAX_CALLS` calls in one string;
* powers whose numeric result would exceed :data:`MAX_POWER_BITS` bits (``10**10**10``), and
  integer powers of an expression above :data:`MAX_EXPONENT` (``y**10**9``: the code generator
  writes ``y**k`` as ``k`` factors), also where sympy combines them (``(y**64)**64``);
* an expression of more than :data:`~etc_gym.plants.codegen.MAX_GENERATED_OPERATIONS` operations as
  generated code (powers of sums nested in each other: ``((y**8+1)**8+1)**8 ...``).

``log(x, base)`` is sympy's ``log(x) / log(base)``: a numeric base must be a positive number other
than 1 (``log(x, 0)``, which sympy reads as 0, is refused).  ``sympy.sympify`` (which calls
``eval``) is never used on user input.
"""

from __future__ import annotations

import ast
import math
from collections.abc import Callable, Mapping, Sequence
from fractions import Fraction
from typing import Any

import numpy as np
import sympy as sp

from etc_gym.checks import is_real_number
from etc_gym.plants.codegen import MAX_GENERATED_OPERATIONS, generated_size
from etc_gym.plants.errors import PlantError

__all__ = [
    "FUNCTIONS",
    "CONSTANTS",
    "MAX_EXPRESSION_LENGTH",
    "MAX_EXPRESSION_DEPTH",
    "MAX_INTEGER_DIGITS",
    "MAX_POWER_BITS",
    "MAX_EXPONENT",
    "MAX_CALL_DEPTH",
    "MAX_CALLS",
    "parse_expression",
    "to_expression",
    "to_symbol",
]

FUNCTIONS: dict[str, Callable[..., sp.Expr]] = {
    "sin": sp.sin,
    "cos": sp.cos,
    "tan": sp.tan,
    "asin": sp.asin,
    "acos": sp.acos,
    "atan": sp.atan,
    "sinh": sp.sinh,
    "cosh": sp.cosh,
    "tanh": sp.tanh,
    "asinh": sp.asinh,
    "acosh": sp.acosh,
    "atanh": sp.atanh,
    "exp": sp.exp,
    "log": sp.log,
    "sqrt": sp.sqrt,
}
"""The functions a plant string may call (one or more positional arguments each, as sympy takes them)."""

CONSTANTS: dict[str, sp.Expr] = {"pi": sp.pi, "E": sp.E}
"""Names of constants in plant strings (a plant symbol of the same name takes precedence)."""

MAX_EXPRESSION_LENGTH = 20_000
"""Longest plant string accepted, in characters."""
MAX_EXPRESSION_DEPTH = 64
"""Deepest nesting of operations in a plant string."""
MAX_INTEGER_DIGITS = 100
"""Most digits of an integer literal in a plant string."""
MAX_POWER_BITS = 4096
"""Largest size, in bits, of the exact number a power of two numbers may produce (``10**10**10`` is refused)."""
MAX_EXPONENT = 64
"""Largest integer exponent of a power of an expression that is not a number (``y**64``; the paper's
plants use at most 3): the generated code writes ``y**k`` as ``k`` products."""
MAX_CALL_DEPTH = 4
"""Deepest nesting of function calls (``sin(exp(tanh(sqrt(y))))``): building a nested call costs sympy
about twice as much per level (12 levels of ``tanh`` took minutes)."""
MAX_CALLS = 64
"""Most function calls in one plant string (each one is a series to expand in the analysis)."""

_OPERATORS: dict[type[ast.operator], Callable[[sp.Expr, sp.Expr], sp.Expr]] = {
    ast.Add: lambda a, b: a + b,
    ast.Sub: lambda a, b: a - b,
    ast.Mult: lambda a, b: a * b,
    ast.Div: lambda a, b: a / b,
}
_NODE_NAMES: dict[type[ast.AST], str] = {
    ast.Attribute: "attribute access",
    ast.Subscript: "a subscript",
    ast.Lambda: "a lambda",
    ast.Compare: "a comparison",
    ast.BoolOp: "a boolean operation",
    ast.IfExp: "a conditional expression",
    ast.List: "a list",
    ast.Tuple: "a tuple",
    ast.Dict: "a dict",
    ast.Set: "a set",
    ast.ListComp: "a comprehension",
    ast.SetComp: "a comprehension",
    ast.DictComp: "a comprehension",
    ast.GeneratorExp: "a generator",
    ast.JoinedStr: "an f-string",
    ast.NamedExpr: "an assignment expression",
    ast.Starred: "a starred expression",
    ast.UnaryOp: "the operator not or ~",
}
_ALLOWED = (
    "numbers, the plant's symbols, pi, E, + - * / ** and unary minus, and calls of "
    + ", ".join(sorted(FUNCTIONS))
    + " with positional arguments"
)


def _refuse(what: str, text: str, found: str) -> PlantError:
    shown = text if len(text) <= 80 else text[:77] + "..."
    return PlantError(f"{what}: {found} is not allowed in a plant expression ({shown!r}); allowed: {_ALLOWED}")


def _power_bits(base: sp.Expr, exponent: sp.Expr) -> float:
    """An upper bound of the bits of ``base ** exponent`` for numbers (0 when it is not computed exactly)."""
    if not (base.is_Number and exponent.is_Number):
        return 0.0
    if not exponent.is_Integer and not exponent.is_Rational:
        return 0.0  # a float power is a float: no exact number grows
    size = max(abs(base.p).bit_length(), abs(base.q).bit_length(), 1) if base.is_Rational else 64
    return size * abs(float(exponent))


class _Builder:
    """Builds a sympy expression from a parsed tree, refusing every node it does not know."""

    def __init__(self, text: str, names: Mapping[str, sp.Symbol], what: str) -> None:
        self.text = text
        self.names = names
        self.what = what
        self.calls = 0
        self.call_depth = 0

    def build(self, node: ast.AST, depth: int) -> sp.Expr:
        if depth > MAX_EXPRESSION_DEPTH:
            raise PlantError(
                f"{self.what}: the plant expression is nested deeper than {MAX_EXPRESSION_DEPTH} levels; "
                "simplify it or build it with sympy"
            )
        if isinstance(node, ast.Constant):
            return self.number(node.value)
        if isinstance(node, ast.Name):
            if node.id in self.names:
                return self.names[node.id]
            if node.id in CONSTANTS:
                return CONSTANTS[node.id]
            if node.id in FUNCTIONS:
                raise _refuse(self.what, self.text, f"the function name {node.id!r} without a call")
            return sp.Symbol(node.id)  # an unknown symbol: the plant's own checks name it
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            operand = self.build(node.operand, depth + 1)
            return -operand if isinstance(node.op, ast.USub) else operand
        if isinstance(node, ast.BinOp) and isinstance(node.op, (ast.Add, ast.Sub)):
            return self.chain(node, depth, (ast.Add, ast.Sub))
        if isinstance(node, ast.BinOp) and isinstance(node.op, (ast.Mult, ast.Div)):
            return self.chain(node, depth, (ast.Mult, ast.Div))
        if isinstance(node, ast.BinOp):
            left, right = self.build(node.left, depth + 1), self.build(node.right, depth + 1)
            if isinstance(node.op, ast.Pow):
                if _power_bits(left, right) > MAX_POWER_BITS:
                    raise PlantError(
                        f"{self.what}: the power {self.segment(node)!r} would be a number of more than "
                        f"{MAX_POWER_BITS} bits; plant expressions take moderate powers"
                    )
                power = left**right
                self.check_powers(power, node)
                return power
            operator = _OPERATORS.get(type(node.op))
            if operator is None:
                raise _refuse(self.what, self.text, f"the operator {type(node.op).__name__}")
            if isinstance(node.op, ast.Div) and right == 0:
                raise PlantError(f"{self.what}: division by zero in the plant expression {self.segment(node)!r}")
            return operator(left, right)
        if isinstance(node, ast.Call):
            return self.call(node, depth)
        kind = _NODE_NAMES.get(type(node), f"a {type(node).__name__} expression")
        raise _refuse(self.what, self.text, f"{kind} ({self.segment(node)!r})")

    def chain(self, node: ast.BinOp, depth: int, operators: tuple[type[ast.operator], ...]) -> sp.Expr:
        """``a + b - c + ...`` (or ``a * b / c ...``) as one level: its operands at ``depth + 1``."""
        operands: list[tuple[ast.operator | None, ast.AST]] = []
        current: ast.AST = node
        while isinstance(current, ast.BinOp) and isinstance(current.op, operators):
            operands.append((current.op, current.right))
            current = current.left
        operands.append((None, current))
        operands.reverse()
        terms = []
        for op, operand in operands:
            value = self.build(operand, depth + 1)
            if isinstance(op, ast.Sub):
                value = -value
            elif isinstance(op, ast.Div):
                if value == 0:
                    raise PlantError(f"{self.what}: division by zero in the plant expression {self.segment(node)!r}")
                value = sp.Pow(value, -1)
            terms.append(value)
        result = sp.Add(*terms) if operators[0] is ast.Add else sp.Mul(*terms)
        if operators[0] is ast.Mult:
            self.check_powers(result, node)  # y**40 * y**40 is y**80
        return result

    def check_powers(self, expr: sp.Expr, node: ast.AST) -> None:
        """Refuse an integer power above :data:`MAX_EXPONENT` of an expression in ``expr``'s top levels."""
        for term in (expr, *expr.args):
            if term.is_Pow and term.exp.is_Integer and not term.base.is_Number and abs(int(term.exp)) > MAX_EXPONENT:
                raise PlantError(
                    f"{self.what}: the power {self.segment(node)!r} has the exponent {_shown_integer(term.exp)}; "
                    f"plant expressions take integer powers up to {MAX_EXPONENT}"
                )

    def call(self, node: ast.Call, depth: int) -> sp.Expr:
        if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
            name = node.func.id if isinstance(node.func, ast.Name) else self.segment(node.func)
            raise _refuse(self.what, self.text, f"a call of {name!r}")
        if node.keywords or any(isinstance(a, ast.Starred) for a in node.args) or not node.args:
            raise _refuse(self.what, self.text, f"the call {self.segment(node)!r} (keyword, starred or no arguments)")
        self.calls += 1
        if self.calls > MAX_CALLS:
            raise PlantError(f"{self.what}: more than {MAX_CALLS} function calls in one plant expression")
        if self.call_depth >= MAX_CALL_DEPTH:
            raise PlantError(
                f"{self.what}: function calls nested more than {MAX_CALL_DEPTH} deep in {self.segment(node)!r}; "
                "give the inner part a symbol of its own or build the expression with sympy"
            )
        self.call_depth += 1
        try:
            args = [self.build(a, depth + 1) for a in node.args]
        finally:
            self.call_depth -= 1
        if node.func.id == "log" and len(args) == 2:
            _check_log_base(args[1], self.what, self.segment(node))
        try:
            return FUNCTIONS[node.func.id](*args)
        except (TypeError, ValueError) as exc:
            raise PlantError(f"{self.what}: {self.segment(node)!r} cannot be built: {exc}") from exc

    def number(self, value: Any) -> sp.Expr:
        if not is_real_number(value):  # a complex, string or boolean literal
            raise _refuse(self.what, self.text, f"the literal {value!r}")
        if isinstance(value, int):
            if len(str(abs(value))) > MAX_INTEGER_DIGITS:
                raise PlantError(f"{self.what}: an integer of more than {MAX_INTEGER_DIGITS} digits")
            return sp.Integer(value)
        if not math.isfinite(value):
            raise PlantError(f"{self.what}: the number {value!r} is not finite")
        return sp.Float(value)

    def segment(self, node: ast.AST) -> str:
        text = ast.get_source_segment(self.text, node) or type(node).__name__
        return text if len(text) <= 60 else text[:57] + "..."


def _shown_integer(value: sp.Integer) -> str:
    text = str(value)
    return text if len(text) <= 20 else f"{text[:8]}...({len(text)} digits)"


def _check_log_base(base: sp.Expr, what: str, segment: str) -> None:
    """``log(x, base)`` is ``log(x) / log(base)``: a numeric base must be a positive real number other than 1."""
    if not base.is_number:
        return  # a symbol's log: defined where the plant's checks let it be
    positive = base.is_extended_real and base.is_positive
    if positive is not True or base.equals(1):
        raise PlantError(
            f"{what}: the base of {segment!r} is {base}; a logarithm's base must be a positive number other than 1"
        )


def parse_expression(text: str, symbols: Sequence[sp.Symbol] = (), what: str = "expression") -> sp.Expr:
    """The sympy expression of ``text``, built without evaluating any Python (see the module docstring).

    :param text: the expression, e.g. ``"y*z + sin(z)"``.
    :param symbols: the plant's symbols; a name in ``text`` resolves to the symbol of that name
        (so its assumptions are kept).
    :param what: the field being read, for messages (``"vector_field[0]"``).
    :raises PlantError: anything outside the grammar, too long, too deep or too large.
    """
    if not isinstance(text, str):
        raise PlantError(f"{what} must be a string here, got {type(text).__name__}")
    if len(text) > MAX_EXPRESSION_LENGTH:
        raise PlantError(
            f"{what}: the plant expression has {len(text)} characters, more than {MAX_EXPRESSION_LENGTH}; "
            "build such an expression with sympy"
        )
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except (SyntaxError, ValueError) as exc:
        reason = exc.msg if isinstance(exc, SyntaxError) else str(exc)
        raise PlantError(f"{what}: {text[:80]!r} is not an expression ({reason})") from None
    except RecursionError:
        raise PlantError(f"{what}: the plant expression is nested too deeply to parse") from None
    names = {str(s): s for s in symbols}
    try:
        expr = _Builder(text.strip(), names, what).build(tree.body, 0)
    except RecursionError:
        raise PlantError(f"{what}: the plant expression is nested too deeply") from None
    for power in expr.atoms(sp.Pow):  # powers sympy combined beyond the ones built (y**64 inside sin(y)**64 ...)
        if power.exp.is_Integer and not power.base.is_Number and abs(int(power.exp)) > MAX_EXPONENT:
            raise PlantError(
                f"{what}: the plant expression has the power {str(power)[:60]!r}; plant expressions take integer "
                f"powers up to {MAX_EXPONENT}"
            )
    if generated_size(expr) > MAX_GENERATED_OPERATIONS:
        raise PlantError(
            f"{what}: the plant expression would be more than {MAX_GENERATED_OPERATIONS} operations as generated "
            "code (its integer powers written as products, nested in each other); simplify it"
        )
    return expr


def to_expression(value: object, symbols: Sequence[sp.Symbol], what: str) -> sp.Expr:
    """One entry of a plant description as a sympy expression: sympy objects and numbers as they
    are, strings through :func:`parse_expression`; anything else is a :class:`PlantError`."""
    if isinstance(value, sp.Basic):
        if not isinstance(value, sp.Expr):
            raise PlantError(f"{what} must be an expression, got the sympy {type(value).__name__} {value}")
        return value
    if isinstance(value, str):
        return parse_expression(value, symbols, what)
    if isinstance(value, (bool, np.bool_)):
        raise PlantError(f"{what} must be an expression or a number, got the boolean {value!r}")
    if isinstance(value, (int, np.integer)):
        return sp.Integer(int(value))
    if isinstance(value, Fraction):
        return sp.Rational(value.numerator, value.denominator)
    if isinstance(value, (float, np.floating)):
        if not math.isfinite(float(value)):
            raise PlantError(f"{what} must be finite, got {value!r}")
        return sp.Float(float(value))
    shown = repr(value)
    raise PlantError(
        f"{what} must be a sympy expression, a number or a string expression, got {type(value).__name__} {shown[:80]}"
    )


def to_symbol(value: object, what: str) -> sp.Symbol:
    """A state or input symbol: a sympy ``Symbol``; anything else (a name string included) is a
    :class:`PlantError` that says how to make symbols from names (``sympy.symbols("y z")``, which
    splits names and evaluates nothing)."""
    if isinstance(value, sp.Symbol):
        return value
    shown = repr(value)
    raise PlantError(
        f"{what} must be sympy Symbols (e.g. sympy.symbols('x1:3'), or sympy.symbols('y z') from names), "
        f"got {type(value).__name__} {shown[:80]}"
    )
