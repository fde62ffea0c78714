"""The resume journal of an evaluation (OUT/progress.jsonl): every finished wave of episodes
recorded as it ends, so that an interrupted evaluation resumes to the results an
uninterrupted one gives.

    journal = WaveJournal(out, journal_key(cfg, results, wanted), resume)
    journal.done[(split, scene, w0)]      # the recorded waves' per-episode success
    journal.add(split, scene, w0, success); journal.finish(splits)
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from typing import Optional

import numpy as np

from ecot_jax.config import Config
from ecot_jax.errors import UserError
from ecot_jax.fsutil import atomic_write_text

log = logging.getLogger("ecot_jax.eval")

JOURNAL_FILE = "progress.jsonl"


def journal_key(cfg: Config, results: dict, wanted) -> dict:
    """What an evaluation's per-wave results depend on: a journal written under another key
    cannot be resumed. The splits are not part of it (each wave's line names its split), so an
    evaluation of other splits resumes the waves of the splits the two share."""
    ev = cfg.eval
    return {"suite": results["suite"], "policy": results["policy"], "checkpoint": results["checkpoint"],
            "step": results["step"], "mode": results["mode"], "seeds": int(ev.seeds), "seed_start": int(ev.seed_start),
            "tasks": sorted(wanted), "batch": int(ev.batch),
            "max_new_tokens": int(ev.max_new_tokens), "temperature": float(ev.temperature),
            "rng_seed": int(cfg.train.seed), "sim": json.loads(json.dumps(dataclasses.asdict(cfg.sim))),
            **{k: results[k] for k in ("action_tokenizer", "tokenizer_source") if k in results},
            # speculative decoding keeps greedy's tokens up to float rounding: a key of its own, named
            # only when on, so that the journals of plain evaluations keep their key
            **({"speculate": int(ev.speculate)} if getattr(ev, "speculate", 0) else {})}


class WaveJournal:
    """OUT/progress.jsonl: a header line (the evaluation's key) and one line per finished wave
    (split, scene, wave offset, per-episode success), each flushed and fsynced as it is
    written, so that an evaluation stopped at any moment loses at most the waves in progress.
    A wave's results depend only on its tasks, seeds, split and offset (each wave is seeded by
    its own offset), so skipping the recorded waves gives an uninterrupted run's results. A
    torn last line (a crash mid-write) is ignored. Once results.json is written, a last line
    `{"finished": [splits]}` says so (`finished`), and resuming that evaluation reruns nothing.

    `resume`: False replaces an old journal; True resumes it and refuses (UserError) one
    written with other settings; "auto" (the sweep's) resumes it if its settings match and
    otherwise starts over."""

    def __init__(self, out: str, key: dict, resume: bool | str):
        self.path = os.path.join(out, JOURNAL_FILE)
        self.done: dict[tuple[str, str, int], list[bool]] = {}
        self.resumed = 0
        self.finished: Optional[list[str]] = None  # the splits of a finished evaluation: its last line
        if not (resume and os.path.exists(self.path) and self._load(key, strict=resume != "auto")):
            if resume is True:
                log.info("--resume: no %s in %s; evaluating from the start", JOURNAL_FILE, out)
            self.done, self.finished = {}, None  # (a journal read in part, then found unusable)
            atomic_write_text(self.path, json.dumps({"key": key}) + "\n")
        self._f = open(self.path, "a")

    @staticmethod
    def _line(wave: tuple[str, str, int], success: list[bool]) -> str:
        return json.dumps({"split": wave[0], "scene": wave[1], "w0": wave[2], "success": success}) + "\n"

    def _load(self, key: dict, strict: bool) -> bool:
        """Read the journal's waves; False (start over) if it is another evaluation's and not
        `strict`, which raises UserError instead."""
        with open(self.path) as f:
            lines = f.read().split("\n")
        try:
            old = dict(json.loads(lines[0])["key"])
        except (ValueError, KeyError, TypeError):
            if not strict:
                return False
            raise UserError(f"--resume: {self.path} is not an evaluation journal; remove it or run without --resume") from None
        old.pop("splits", None)  # journals before the splits left the key: their lines name the split
        if old != key:
            diff = sorted(k for k in set(old) | set(key) if old.get(k) != key.get(k))
            what = ", ".join(f"{k}: {old.get(k)!r} there, {key.get(k)!r} now" for k in diff)
            if not strict:
                log.info("%s was written by an evaluation with other settings (%s): evaluating from the start",
                         self.path, ", ".join(diff))
                return False
            raise UserError(f"--resume: {self.path} was written by an evaluation with other settings "
                            f"({what}); resume with the same arguments, or run without --resume to start again")
        body = [ln for ln in lines[1:] if ln.strip()]
        finished = None
        for i, ln in enumerate(body):
            try:
                r = json.loads(ln)
                if "finished" in r:
                    finished = [str(x) for x in r["finished"]]
                    continue
                wave, success = (str(r["split"]), str(r["scene"]), int(r["w0"])), [bool(x) for x in r["success"]]
            except (ValueError, KeyError, TypeError):
                if i == len(body) - 1:  # torn by an interruption mid-write: that wave runs again
                    break
                if not strict:
                    return False
                raise UserError(f"--resume: {self.path} line {i + 2} is corrupt; run without --resume to start again") from None
            self.done[wave] = success
            finished = None  # waves after a finished line: another evaluation of more splits began
        self.finished = finished
        self.resumed = sum(len(s) for s in self.done.values())
        if self.done:
            log.info("--resume: %d waves (%d episodes) already evaluated in %s", len(self.done), self.resumed, self.path)
        if lines[-1].strip():  # a torn last line: cut it off before appending after it
            atomic_write_text(self.path, lines[0] + "\n" + "".join(self._line(k, v) for k, v in self.done.items()))
        return True

    def _write(self, line: str) -> None:
        self._f.write(line)
        self._f.flush()
        os.fsync(self._f.fileno())

    def add(self, split: str, scene: str, w0: int, success) -> None:
        wave, s = (split, scene, int(w0)), [bool(x) for x in np.asarray(success)]
        self._write(self._line(wave, s))
        self.done[wave] = s

    def finish(self, splits: list[str]) -> None:
        """Record that the evaluation of `splits` wrote its results, and close the journal."""
        self._write(json.dumps({"finished": list(splits)}) + "\n")
        self.finished = list(splits)
        self.close()

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()
