"""Episode quality: returns, success, percentiles, %BC selections, the `--where` expression language, and the
rank statistics that show whether a reward orders episodes the way their quality does. Pure functions over
polars frames; reading and writing the store is the pipelines' business."""

from __future__ import annotations

import ast
import io
import math
import re
import tokenize
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import polars as pl

from dtdata import schemas as S
from dtdata.errors import ConfigError

#: `--reward recorded` ranks by the reward column as recorded in the source file
SOURCE = "source"
LENGTH = "length"
FILTER_KEYS = "filter_keys"
SUCCESS_STEP = S.SUCCESS_STEP
STEPS_SEEN = "steps_seen"  # steps counted per episode while aggregating; checked against `length`


# --- returns and percentiles -------------------------------------------------------------------------------


def episode_stats(steps: pl.DataFrame, rewards: Sequence[str], *, success: bool) -> pl.DataFrame:
    """One row per episode of `steps` (episode, step, reward columns, success): returns, success, success_step.

    Partial results (one per row group) combine exactly with `combine_stats`, so no part is read whole.
    """
    aggs = [pl.len().cast(pl.Int64).alias(STEPS_SEEN)]
    aggs += [pl.col(S.steps_reward_column(r)).cast(pl.Float64).sum().alias(S.return_column(r)) for r in rewards]
    if success:
        first = pl.col(S.STEP).filter(pl.col(S.SUCCESS)).min().cast(pl.Int64) + 1
        aggs += [pl.col(S.SUCCESS).any().alias(S.SUCCESS), first.alias(SUCCESS_STEP)]
    return steps.group_by(S.EPISODE).agg(aggs)


def combine_stats(parts: Sequence[pl.DataFrame], rewards: Sequence[str], *, success: bool) -> pl.DataFrame:
    """Merge per-row-group `episode_stats` into one row per episode (an episode may span row groups)."""
    if not parts:
        schema: dict[str, Any] = {S.EPISODE: pl.Int64, STEPS_SEEN: pl.Int64}
        schema |= {S.return_column(r): pl.Float64 for r in rewards}
        if success:
            schema |= {S.SUCCESS: pl.Boolean, SUCCESS_STEP: pl.Int64}
        return pl.DataFrame(schema=schema)
    aggs = [pl.col(STEPS_SEEN).sum(), *(pl.col(S.return_column(r)).sum() for r in rewards)]
    if success:
        aggs += [pl.col(S.SUCCESS).any(), pl.col(SUCCESS_STEP).min()]
    return pl.concat(parts).group_by(S.EPISODE).agg(aggs).sort(S.EPISODE)


def percentile_expr(column: str) -> pl.Expr:
    """100·(rank − 1)/(n − 1) with the average rank (ties share it); 100 when n = 1."""
    n = pl.col(column).count()
    rank = pl.col(column).rank("average")
    return pl.when(n > 1).then(100.0 * (rank - 1) / (n - 1)).otherwise(pl.lit(100.0)).cast(pl.Float64)


def add_percentiles(episodes: pl.DataFrame, rewards: Sequence[str]) -> pl.DataFrame:
    """`percentile.<r>` for every reward, over all rows of `episodes` (one task's episodes)."""
    return episodes.with_columns(
        percentile_expr(S.return_column(r)).alias(S.percentile_column(r)) for r in rewards
    )


# --- selections ---------------------------------------------------------------------------------------------


def parse_top(text: str | float) -> float:
    """`--top` as a fraction in (0, 1]: "10%" and "10" mean 10%, "0.1" too (a bare number below 1 is a fraction)."""
    raw = str(text).strip()
    try:
        value = float(raw.rstrip("%").strip())
    except ValueError:
        raise ConfigError(f"--top must look like 10%, 0.1 or 10, got {raw!r}") from None
    fraction = value / 100 if raw.endswith("%") or value >= 1 else value
    if not (0 < fraction <= 1) or math.isnan(fraction):
        raise ConfigError(f"--top must be in (0, 100%], got {raw!r}")
    return fraction


def ranked(episodes: pl.DataFrame, return_col: str) -> pl.DataFrame:
    """Episodes best first: descending return, ties by lower episode id."""
    if return_col not in episodes.columns:
        raise ConfigError(f"no column {return_col!r} to rank by")
    return episodes.sort([return_col, S.EPISODE], descending=[True, False], nulls_last=True)


def _floor(x: float) -> int:
    # 0.29 * 100 is 28.999999999999996 in floats; a share written as a percentage means the exact product
    return math.floor(round(x, 9))


def top_trajectories(episodes: pl.DataFrame, return_col: str, fraction: float) -> pl.DataFrame:
    """The max(1, floor(X·n)) highest-return episodes."""
    k = max(1, _floor(fraction * episodes.height))
    return ranked(episodes, return_col).head(k)


def top_steps(episodes: pl.DataFrame, return_col: str, fraction: float) -> pl.DataFrame:
    """The DT paper's %BC: whole episodes in descending return while their total length ≤ X·(all steps)."""
    budget = _floor(fraction * int(episodes[LENGTH].sum()))
    best = ranked(episodes, return_col)
    keep = (pl.col(LENGTH).cum_sum() <= budget) | (pl.int_range(pl.len()) == 0)
    # a prefix, not a knapsack: stop at the first episode that does not fit
    return best.filter(keep.cum_min())


#: `--by` -> selection rule
TOP_BY: dict[str, Callable[[pl.DataFrame, str, float], pl.DataFrame]] = {
    "trajectories": top_trajectories,
    "steps": top_steps,
}


def filter_episodes(
    episodes: pl.DataFrame,
    where: str | pl.Expr | None = None,
    masks: Sequence[str] = (),
    sources: Sequence[str] | None = None,
) -> pl.DataFrame:
    """The episodes in all of `sources`, carrying every filter key of `masks`, for which `where` holds."""
    cond = pl.lit(True)
    if sources is not None:
        cond = cond & pl.col(SOURCE).is_in(list(sources))
    for mask in masks:
        cond = cond & pl.col(FILTER_KEYS).list.contains(pl.lit(mask))
    keep = episodes.select(cond.alias("_keep")).to_series()
    if where is not None:
        keep = keep & _condition(episodes, where)
    return episodes.filter(keep)


def _condition(episodes: pl.DataFrame, where: str | pl.Expr) -> pl.Series:
    """`where` evaluated on every episode; it must give booleans."""
    expr = parse_where(where, episodes.schema) if isinstance(where, str) else where
    try:
        keep = episodes.select(expr.alias("_keep")).to_series()
    except pl.exceptions.PolarsError as exc:
        first = str(exc).strip().splitlines()[0]
        raise ConfigError(f"{where!s} cannot be evaluated: {first}", field="--where") from None
    if keep.dtype != pl.Boolean:
        raise ConfigError(f"{where!s} is not a condition (it gives {keep.dtype}, not true/false)", field="--where")
    return keep


# --- the --where expression language ------------------------------------------------------------------------

_ALLOWED = "allowed: column names, literals, comparisons, and/or/not, in [list], \"key\" in filter_keys, arithmetic"
_COMPARE = {
    ast.Eq: lambda a, b: a == b, ast.NotEq: lambda a, b: a != b, ast.Lt: lambda a, b: a < b,
    ast.LtE: lambda a, b: a <= b, ast.Gt: lambda a, b: a > b, ast.GtE: lambda a, b: a >= b,
}
_ARITH = {
    ast.Add: lambda a, b: a + b, ast.Sub: lambda a, b: a - b, ast.Mult: lambda a, b: a * b,
    ast.Div: lambda a, b: a / b, ast.FloorDiv: lambda a, b: a // b, ast.Mod: lambda a, b: a % b,
    ast.Pow: lambda a, b: a**b,
}
_KINDS = {
    ast.Call: "a function call", ast.Attribute: "an attribute access", ast.Subscript: "a subscript",
    ast.Lambda: "a lambda", ast.NamedExpr: "an assignment", ast.IfExp: "a conditional expression",
    ast.Starred: "a starred expression", ast.JoinedStr: "an f-string",
}
#: `return.dense` is a column, but `return` is a Python keyword: it is renamed to this (same length) to parse
_RETURN_ALIAS = "RETURN"


def parse_where(text: str, schema: Mapping[str, pl.DataType]) -> pl.Expr:
    """A `--where` expression over episode columns as a polars expression, without evaluating any Python.

    Names are columns (dotted names such as `percentile.dense` too); anything beyond the language raises
    ConfigError naming the offending part.
    """
    source = _alias_return(text)
    try:
        tree = ast.parse(source.strip(), mode="eval")
    except SyntaxError as exc:
        raise ConfigError(f"{text!r} is not a valid expression ({exc.msg})", field="--where") from None
    return _Where(source.strip(), schema).expr(tree.body)


def _alias_return(text: str) -> str:
    try:
        tokens = list(tokenize.generate_tokens(io.StringIO(text).readline))
    except (tokenize.TokenError, SyntaxError):
        return text  # ast.parse reports it
    lines = text.split("\n")
    for tok, nxt in zip(tokens, tokens[1:], strict=False):
        if tok.type == tokenize.NAME and tok.string == "return" and nxt.string == ".":
            row, col = tok.start
            line = lines[row - 1]
            lines[row - 1] = line[:col] + _RETURN_ALIAS + line[col + len("return"):]
    return "\n".join(lines)


class _Where:
    """AST -> polars, node by node; unknown nodes are refused, never evaluated."""

    def __init__(self, source: str, schema: Mapping[str, pl.DataType]) -> None:
        self.source = source
        self.schema = schema

    def fail(self, node: ast.AST, why: str, *, hint: str = _ALLOWED) -> ConfigError:
        part = ast.get_source_segment(self.source, node) or type(node).__name__
        part = part.replace(_RETURN_ALIAS + ".", "return.")
        return ConfigError(f"{why}: {part!r} ({hint})", field="--where")

    def column(self, node: ast.AST) -> str | None:
        """The column a Name or dotted Attribute chain names, if it is one."""
        if isinstance(node, ast.Name):
            return "return" if node.id == _RETURN_ALIAS else node.id
        if isinstance(node, ast.Attribute):
            head = self.column(node.value)
            return None if head is None else f"{head}.{node.attr}"
        return None

    def expr(self, node: ast.AST) -> pl.Expr:
        if isinstance(node, ast.Name | ast.Attribute):
            name = self.column(node)
            if name in self.schema:
                return pl.col(name)
            if isinstance(node, ast.Attribute):
                why = f"{_KINDS[ast.Attribute]} is not allowed (and no column has that name)"
                if name is not None and name.startswith(("return.", "percentile.")):
                    why += "; `dtdata quality` computes return and percentile columns"
                raise self.fail(node, why)
            hint = f"columns: {', '.join(self.schema)}"
            raise self.fail(node, "unknown column", hint=hint)
        if isinstance(node, ast.Constant):
            if not isinstance(node.value, str | int | float | bool) and node.value is not None:
                raise self.fail(node, f"{type(node.value).__name__} literals are not allowed")
            return pl.lit(node.value)
        if isinstance(node, ast.BoolOp):
            parts = [self.expr(v) for v in node.values]
            out = parts[0]
            for p in parts[1:]:
                out = (out & p) if isinstance(node.op, ast.And) else (out | p)
            return out
        if isinstance(node, ast.UnaryOp):
            return self.unary(node)
        if isinstance(node, ast.BinOp):
            op = _ARITH.get(type(node.op))
            if op is None:
                raise self.fail(node, "bitwise operators are not allowed (write and/or/not)")
            return op(self.expr(node.left), self.expr(node.right))
        if isinstance(node, ast.Compare):
            return self.compare(node)
        raise self.fail(node, _KINDS.get(type(node), f"a {type(node).__name__} expression") + " is not allowed")

    def unary(self, node: ast.UnaryOp) -> pl.Expr:
        inner = self.expr(node.operand)
        if isinstance(node.op, ast.Not):
            return ~inner
        if isinstance(node.op, ast.USub):
            return -inner
        if isinstance(node.op, ast.UAdd):
            return inner
        raise self.fail(node, "bitwise operators are not allowed (write and/or/not)")

    def compare(self, node: ast.Compare) -> pl.Expr:
        """Chained like Python: `a < b <= c` is `a < b and b <= c`."""
        out: pl.Expr | None = None
        left = node.left
        for op, right in zip(node.ops, node.comparators, strict=True):
            term = self.compare_one(left, op, right, node)
            out = term if out is None else out & term
            left = right
        assert out is not None
        return out

    def compare_one(self, left: ast.AST, op: ast.cmpop, right: ast.AST, node: ast.AST) -> pl.Expr:
        if isinstance(op, ast.In | ast.NotIn):
            term = self.membership(left, right, node)
            return ~term if isinstance(op, ast.NotIn) else term
        none_right = isinstance(right, ast.Constant) and right.value is None
        if isinstance(op, ast.Is | ast.IsNot | ast.Eq | ast.NotEq) and none_right:
            # SQL-like null semantics would make `x == None` select nothing; mean what Python means
            null = self.expr(left).is_null()
            return null if isinstance(op, ast.Is | ast.Eq) else ~null
        if isinstance(op, ast.Is | ast.IsNot):
            raise self.fail(node, "`is` only compares with None")
        return _COMPARE[type(op)](self.expr(left), self.expr(right))

    def membership(self, left: ast.AST, right: ast.AST, node: ast.AST) -> pl.Expr:
        if isinstance(right, ast.List | ast.Tuple | ast.Set):
            values = [self.literal(e) for e in right.elts]
            kinds = {"text" if isinstance(v, str) else "bool" if isinstance(v, bool) else "number" for v in values}
            if len(kinds) > 1:
                raise self.fail(right, f"list members must be of one kind (this list mixes {' and '.join(sorted(kinds))})")
            return self.expr(left).is_in(values)
        name = self.column(right)
        if name in self.schema and isinstance(self.schema[name], pl.List | pl.Array):
            return pl.col(name).list.contains(self.expr(left))
        raise self.fail(node, "`in` needs a list literal like [\"ph\", \"mh\"] or a list column such as filter_keys")

    def literal(self, node: ast.AST) -> Any:
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub | ast.UAdd):
            value = self.literal(node.operand)
            if isinstance(value, int | float) and not isinstance(value, bool):
                return -value if isinstance(node.op, ast.USub) else value
        if isinstance(node, ast.Constant) and isinstance(node.value, str | int | float | bool):
            return node.value
        raise self.fail(node, "list members must be literals")


# --- rank statistics ----------------------------------------------------------------------------------------

#: source tiers, best first, as ranks: PH above MH above MG
TIER = S.TIER


def _spearman(frame: pl.DataFrame, a: pl.Expr, b: pl.Expr) -> float | None:
    if frame.height < 2:
        return None
    value = frame.select(pl.corr(a, b, method="spearman").alias("rho")).item()
    return None if value is None or math.isnan(value) else float(value)


def rank_correlations(episodes: pl.DataFrame, reward: str) -> dict[str, float | None]:
    """Spearman ρ of the return with success, with −length among successes, and with the source tier."""
    ret = pl.col(S.return_column(reward))
    out: dict[str, float | None] = {"success": None, "speed": None, "tier": None}
    if S.SUCCESS in episodes.columns:
        out["success"] = _spearman(episodes, ret, pl.col(S.SUCCESS).cast(pl.Float64))
        wins = episodes.filter(pl.col(S.SUCCESS))
        out["speed"] = _spearman(wins, ret, -pl.col(LENGTH).cast(pl.Float64))
    tiered = episodes.filter(pl.col(SOURCE).is_in(list(TIER)))
    out["tier"] = _spearman(tiered, ret, pl.col(SOURCE).replace_strict(TIER, return_dtype=pl.Float64))
    return out


def source_summary(episodes: pl.DataFrame, reward: str) -> list[dict[str, Any]]:
    """Per source, best tier first: episodes, success rate, mean length, return p10/p50/p90, mean percentile."""
    ret = pl.col(S.return_column(reward))
    aggs = [
        pl.len().alias("episodes"), pl.col(LENGTH).mean().alias("mean_length"),
        ret.quantile(0.1, "linear").alias("return_p10"), ret.quantile(0.5, "linear").alias("return_p50"),
        ret.quantile(0.9, "linear").alias("return_p90"),
        pl.col(S.percentile_column(reward)).mean().alias("mean_percentile"),
    ]
    aggs.append(pl.col(S.SUCCESS).mean().alias("success_rate") if S.SUCCESS in episodes.columns
                else pl.lit(None, pl.Float64).alias("success_rate"))
    rows = episodes.group_by(SOURCE).agg(aggs).to_dicts()
    return sorted(rows, key=lambda r: (-TIER.get(r[SOURCE], 0), r[SOURCE]))


def default_selection_name(fraction: float, by: str) -> str:
    """`top10` for --top 10% by trajectories, `top10-steps` by steps."""
    pct = re.sub(r"\.?0+$", "", f"{100 * fraction:.6f}")
    return f"top{pct}" + ("" if by == "trajectories" else f"-{by}")
