"""The job kinds the server runs, by name, and the processing job's entry point.

An entry is "module:function" (a kind queued by hand or by the server), or a `JobKind`
that follows another kind: the executor queues it when that one succeeds for a verified
session holding the files it needs (server.jobs.queue_followers).
"""

from __future__ import annotations

from server.catalog import FileKind
from server.jobs import JobContext, JobError, JobKind, KindTable

_PARTIALS = "server.exports.jobs:remove_dead_partials"  # what a killed export leaves

JOB_KINDS: KindTable = {
    "ingest": "server.pipeline.ingest:run_job",
    "process": JobKind("server.job_kinds:run_process", follows="ingest", needs=(FileKind.GOPRO,)),
    "export": JobKind("server.exports.jobs:run_export_job", on_cancel=_PARTIALS),
    # named datasets grow with every processed session that matches them
    "dataset": JobKind(
        "server.exports.jobs:run_dataset_job", follows="process", on_cancel=_PARTIALS
    ),
    # a GPU where the cluster has one (server.jobs_ray); the embedded executor ignores it
    "train": JobKind(
        "server.trainers.runs:run_job",
        cpus=2,
        gpus=1,
        on_cancel="server.trainers.runs:after_cancel",
    ),
}


def run_process(ctx: JobContext) -> str:
    """Align, cut and measure a session (server.pipeline.process, another issue's stages)."""
    try:
        from server.pipeline.process import process_session, render_summary_text
    except ImportError as exc:
        raise JobError(f"processing is not available: {exc}") from exc
    summary = process_session(ctx.root.session_dir(ctx.session_id), progress=ctx.progress)
    return render_summary_text(summary)
