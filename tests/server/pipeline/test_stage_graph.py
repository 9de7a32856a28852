"""The stage runner on small declared stages that read and write real files: order, staleness,
skips and refusals with their outputs removed downstream, --stage and --force."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from server.pipeline.process import (
    ProcessingError,
    StageGraphError,
    process_session,
    read_summary,
    resolve_order,
)
from server.pipeline.stage import Stage, StageContext, StageRefused, StageSkipped


class Toy:
    """Stages a -> b (needs a) -> d (needs b); c uses b. Each reads raw/<name>.txt (and the
    outputs of its upstream stages) and writes derived/<name>.out; runs are counted."""

    def __init__(self) -> None:
        self.runs: list[str] = []
        self.versions = {"a": 1, "b": 1, "c": 1, "d": 1}

    def stage(self, name: str, needs=(), uses=()) -> Stage:
        def inputs(ctx: StageContext) -> list[Path]:
            src = ctx.raw / f"{name}.txt"
            if (ctx.raw / f"{name}.skip").exists():
                raise StageSkipped(f"{name} does not apply")
            if (ctx.raw / f"{name}.refuse").exists():
                raise StageRefused(f"{name} cannot run")
            return [src]

        def run(ctx: StageContext) -> str:
            self.runs.append(name)
            if (ctx.raw / f"{name}.crash").exists():
                (ctx.derived / f"{name}.out").write_text("half")
                raise RuntimeError("a bug")
            parts = [(ctx.raw / f"{name}.txt").read_text()]
            for dep in (*needs, *uses):
                out = ctx.derived / f"{dep}.out"
                parts.append(out.read_text() if out.exists() else f"<no {dep}: {ctx.absent}>")
            ctx.derived.mkdir(exist_ok=True)
            (ctx.derived / f"{name}.out").write_text("+".join(parts))
            return f"{name} wrote {len(parts)} parts"

        return Stage(
            name=name,
            version=self.versions[name],
            run=run,
            inputs=inputs,
            outputs=(f"{name}.out",),
            needs=needs,
            uses=uses,
        )

    def stages(self) -> list[Stage]:
        # listed out of order on purpose: the runner orders them
        return [
            self.stage("d", needs=("b",)),
            self.stage("c", uses=("b",)),
            self.stage("b", needs=("a",)),
            self.stage("a"),
        ]


@pytest.fixture
def session(tmp_path) -> Path:
    raw = tmp_path / "sessions" / "s" / "raw"
    raw.mkdir(parents=True)
    for name in "abcd":
        (raw / f"{name}.txt").write_text(name.upper())
    return raw.parent


def _status(summary) -> dict[str, str]:
    return {r.name: r.status for r in summary.stages}


def _touch(path: Path) -> None:
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))


def test_order_follows_needs_and_uses():
    toy = Toy()
    assert [s.name for s in resolve_order(toy.stages())] == ["a", "b", "d", "c"]


def test_order_errors_name_the_problem():
    toy = Toy()
    with pytest.raises(StageGraphError, match="'b' needs 'zz', which is not registered"):
        resolve_order([toy.stage("a"), toy.stage("b", needs=("zz",))])
    with pytest.raises(StageGraphError, match="cycle: a -> b -> a|cycle: b -> a -> b"):
        resolve_order([toy.stage("a", uses=("b",)), toy.stage("b", needs=("a",))])
    with pytest.raises(StageGraphError, match="two stages are named 'a'"):
        resolve_order([toy.stage("a"), toy.stage("a")])


def test_reruns_only_what_is_stale(session):
    toy = Toy()
    first = process_session(session, stages=toy.stages())
    assert _status(first) == dict.fromkeys("abdc", "ran")
    assert (session / "derived" / "d.out").read_text() == "D+B+A"
    assert (session / "derived" / "c.out").read_text() == "C+B+A"
    toy.runs.clear()
    again = process_session(session, stages=toy.stages())
    assert _status(again) == dict.fromkeys("abdc", "unchanged") and toy.runs == []

    _touch(session / "raw" / "b.txt")  # b's input: b and everything reading b's output
    third = process_session(session, stages=toy.stages())
    assert _status(third) == {"a": "unchanged", "b": "ran", "d": "ran", "c": "ran"}

    toy.runs.clear()
    toy.versions["a"] = 2  # new code in a: its output is new, so everything downstream reruns
    fourth = process_session(session, stages=toy.stages())
    assert toy.runs == ["a", "b", "d", "c"]
    assert all(r.seconds >= 0 for r in fourth.stages)

    toy.runs.clear()
    (session / "derived" / "c.out").unlink()  # a missing output makes its stage stale
    process_session(session, stages=toy.stages())
    assert toy.runs == ["c"]


def test_a_skipped_stage_removes_its_outputs_and_those_of_what_needs_it(session):
    toy = Toy()
    process_session(session, stages=toy.stages())
    (session / "raw" / "a.skip").touch()
    summary = process_session(session, stages=toy.stages())
    derived = session / "derived"
    assert _status(summary) == {"a": "skipped", "b": "skipped", "d": "skipped", "c": "ran"}
    detail = {r.name: r.detail for r in summary.stages}
    assert detail["a"] == "a does not apply"
    assert detail["b"] == detail["d"] == "a skipped: a does not apply"
    assert not any((derived / f"{n}.out").exists() for n in "abd")
    # c only uses b: it runs without it and is told why b is absent
    assert (derived / "c.out").read_text() == (
        "C+<no b: {'b': 'was skipped: a skipped: a does not apply'}>"
    )
    stamps = json.loads((derived / ".stamps.json").read_text())["stages"]
    assert sorted(stamps) == ["c"]
    (session / "raw" / "a.skip").unlink()
    assert _status(process_session(session, stages=toy.stages())) == dict.fromkeys("abdc", "ran")


def test_a_refusal_cleans_downstream_then_fails_with_the_reason(session):
    toy = Toy()
    process_session(session, stages=toy.stages())
    (session / "raw" / "b.refuse").touch()
    with pytest.raises(ProcessingError, match="b refused: b cannot run") as info:
        process_session(session, stages=toy.stages())
    derived = session / "derived"
    assert _status(info.value.summary) == {
        "a": "unchanged",
        "b": "refused",
        "d": "blocked",
        "c": "ran",
    }
    assert not (derived / "b.out").exists() and not (derived / "d.out").exists()
    assert (derived / "a.out").exists()
    report = read_summary(session)  # the report is kept for the page even though it failed
    assert {r.name: r.detail for r in report.stages}["d"] == "b refused: b cannot run"


def test_a_crashing_stage_leaves_nothing_half_written(session):
    toy = Toy()
    process_session(session, stages=toy.stages())
    (session / "raw" / "a.crash").touch()
    _touch(session / "raw" / "a.txt")
    with pytest.raises(RuntimeError, match="a bug"):
        process_session(session, stages=toy.stages())
    assert not (session / "derived" / "a.out").exists()
    assert "a" not in json.loads((session / "derived" / ".stamps.json").read_text())["stages"]


def test_only_runs_the_stage_and_what_it_needs(session):
    toy = Toy()
    summary = process_session(session, only="b", stages=toy.stages())
    assert _status(summary) == {"a": "ran", "b": "ran"}  # d and c not asked for
    assert not (session / "derived" / "d.out").exists()
    toy.runs.clear()
    forced = process_session(session, only=["b"], force=True, stages=toy.stages())
    assert _status(forced) == {"a": "unchanged", "b": "ran"} and toy.runs == ["b"]
    everything = process_session(session, force=True, stages=toy.stages())
    assert _status(everything) == dict.fromkeys("abdc", "ran")
    with pytest.raises(StageGraphError, match="no stage 'nope'; the stages are a, b, d, c"):
        process_session(session, only="nope", stages=toy.stages())


def test_only_a_refused_stage_still_removes_what_needs_it(session):
    toy = Toy()
    process_session(session, stages=toy.stages())
    (session / "raw" / "a.refuse").touch()
    with pytest.raises(ProcessingError) as info:
        process_session(session, only="a", stages=toy.stages())
    # b and d were not asked for, but they were built on a: they go too
    assert _status(info.value.summary) == {"a": "refused", "b": "blocked", "d": "blocked"}
    assert sorted(p.name for p in (session / "derived").glob("*.out")) == ["c.out"]
