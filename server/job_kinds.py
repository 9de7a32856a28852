"""The job kinds the server runs, by name, and the processing job's entry point."""

from __future__ import annotations

from server.jobs import JobContext, JobError

JOB_KINDS: dict[str, str] = {
    "ingest": "server.pipeline.ingest:run_job",
    "process": "server.job_kinds:run_process",
    "train": "server.trainers.runs:run_job",
}


def run_process(ctx: JobContext) -> str:
    """Align, cut and measure a session (server.pipeline.process, another issue's stages)."""
    try:
        from server.pipeline.process import process_session, render_summary_text
    except ImportError as exc:
        raise JobError(f"processing is not available: {exc}") from exc
    summary = process_session(ctx.root.session_dir(ctx.session_id), progress=ctx.progress)
    return render_summary_text(summary)
