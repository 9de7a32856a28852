"""The `export` and `dataset` job kinds (named in server.job_kinds.JOB_KINDS).

- `export`: params `format`, `name` (the dataset's name under `<data root>/exports/`),
  `session_ids`, optional `episodes`, `task`, `force`.
- `dataset`: queued for a session after its processing; rebuilds every named dataset the
  session matches (server.exports.datasets). Without a session: params `name`, that one.
"""

from __future__ import annotations

from server.exports import datasets
from server.exports.errors import ExportError
from server.exports.registry import get_format
from server.exports.run import PARTIAL, export_sessions, remove_stale_partials
from server.exports.spec import ExportOptions
from server.jobs import JobContext, JobError


def export_target(ctx: JobContext, fmt_name: str, name: str):
    fmt = get_format(fmt_name)
    if not name or "/" in name or name.startswith("."):
        raise JobError(f"not a valid export name: {name!r}")
    suffix = fmt.suffix if fmt.is_file and not name.endswith(fmt.suffix) else ""
    return ctx.root.exports / f"{name}{suffix}"


def run_export_job(ctx: JobContext) -> str:
    p = ctx.params
    try:
        out = export_target(ctx, p["format"], p["name"])
        dirs = [ctx.root.session_dir(s) for s in p["session_ids"]]
        result = export_sessions(
            dirs,
            p["format"],
            out,
            episodes=p.get("episodes"),
            force=bool(p.get("force", False)),
            options=ExportOptions(**{**p.get("options", {}), "task": p.get("task", "")}),
            progress=ctx.progress,
        )
    except (ExportError, KeyError, ValueError) as exc:
        raise JobError(str(exc)) from exc
    s = result.provenance.stats
    return f"{result.path.name}: {s.episodes} episodes, {s.frames} frames"


def run_dataset_job(ctx: JobContext) -> str:
    if ctx.session_id is not None:
        names = [d.name for d in datasets.datasets_for_session(ctx.root, ctx.session_id)]
    else:
        names = [ctx.params["name"]]
    if not names:
        return "no dataset matches this session"
    lines = []
    for i, name in enumerate(names):
        try:
            result = datasets.build(ctx.root, name, _share(ctx, i, len(names), name))
        except ExportError as exc:
            lines.append(f"{name}: not rebuilt: {exc}")
            continue
        if result is None:
            lines.append(f"{name}: no ready session yet")
        else:
            s = result.provenance.stats
            lines.append(f"{name}: {s.episodes} episodes, {s.frames} frames")
    return "\n".join(lines)


def remove_dead_partials(root, params: dict) -> None:
    """The `export` and `dataset` kinds' `on_cancel`: the partial folders of exports whose
    process no longer runs (a killed worker's), anywhere under the exports folder."""
    for partial in root.exports.rglob(f".*{PARTIAL}*"):
        name = partial.name[1:].rsplit(PARTIAL, 1)[0]
        remove_stale_partials(partial.parent / name)


def _share(ctx: JobContext, i: int, n: int, name: str):
    return lambda f, m: ctx.progress((i + f) / n, f"{name}: {m}")
