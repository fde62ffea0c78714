"""Per-step embodied reasoning: the `ReasoningRecord` type and its ECoT string and JSON forms.

A record renders to ECoT's reasoning string in the LIBERO tag order (TASK first when
present), e.g.

    PLAN: {'0': 'move to the black bowl', '1': 'grasp the black bowl'} VISIBLE OBJECTS:
    {'black bowl 1': [[147, 70], [176, 104]]} SUBTASK REASONING: ... SUBTASK: ...
    MOVE REASONING: ... MOVE: move left GRIPPER POSITION: [131, 104]

(one line: the `"TAG value"` pairs joined by single spaces), and parses back exactly:
`render(parse(s)) == s` and `parse(render(r)) == r`. `segments(record)` gives the reasoning
steps as exact substrings of the rendered string, so dropping steps is joining a subset.
ECoT's storage form `TAG@value@TAG@value...` (`to_storage`/`from_storage`) and the LIBERO
(ECoT-Lite) and Bridge (ECoT) annotation JSON layouts convert to and from the same record.

Free-text values (task, subtask, reasons, move) may hold commas, quotes, colons, brackets
and '@', but not a tag header such as `MOVE:` at a word start: that would make the string
ambiguous, so `render` refuses it. Plan steps and object names live inside Python literal
reprs and may hold anything.
"""

from __future__ import annotations

import ast
import json
import math
import numbers
import re
from dataclasses import dataclass, field
from typing import Any, Iterable, Optional, Sequence

TASK_TAG = "TASK:"
PLAN_TAG = "PLAN:"
OBJECTS_TAG = "VISIBLE OBJECTS:"
SUBTASK_REASON_TAG = "SUBTASK REASONING:"
SUBTASK_TAG = "SUBTASK:"
MOVE_REASON_TAG = "MOVE REASONING:"
MOVE_TAG = "MOVE:"
GRIPPER_TAG = "GRIPPER POSITION:"
ACTION_TAG = "ACTION:"

# ECoT's LIBERO order (the reasoning steps); TASK, when present, comes before all of them.
TAGS: tuple[str, ...] = (PLAN_TAG, OBJECTS_TAG, SUBTASK_REASON_TAG, SUBTASK_TAG, MOVE_REASON_TAG,
                         MOVE_TAG, GRIPPER_TAG)
ALL_TAGS: tuple[str, ...] = (TASK_TAG,) + TAGS

# Free-text fields by tag (the others hold Python literals).
_TEXT_FIELD = {TASK_TAG: "task", SUBTASK_REASON_TAG: "subtask_reason", SUBTASK_TAG: "subtask",
               MOVE_REASON_TAG: "move_reason", MOVE_TAG: "move"}
_LITERAL_TAGS = (PLAN_TAG, OBJECTS_TAG, GRIPPER_TAG)

# A tag header at a word start (start of text, after whitespace or '@').
_HEADER_RE = re.compile(r"(?<![^\s@])(?:" + "|".join(re.escape(t) for t in ALL_TAGS + (ACTION_TAG,)) + ")")

Box = tuple[int, int, int, int]


def _as_int(v: Any, what: str) -> int:
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        raise ValueError(f"{what}: expected an integer pixel coordinate, got {v!r}")
    if isinstance(v, numbers.Integral):
        return int(v)
    f = float(v)
    if not f.is_integer():
        raise ValueError(f"{what}: expected an integer pixel coordinate, got {v!r} (round it first)")
    return int(f)


def _as_box(box: Any, what: str) -> Box:
    """[x1, y1, x2, y2] or [[x1, y1], [x2, y2]] -> (x1, y1, x2, y2) of ints."""
    try:
        seq = list(box)
    except TypeError:
        raise ValueError(f"{what}: expected a box [x1, y1, x2, y2] or [[x1, y1], [x2, y2]], got {box!r}") from None
    if len(seq) == 2 and all(not isinstance(p, (str, bytes)) and hasattr(p, "__len__") and len(p) == 2 for p in seq):
        seq = [seq[0][0], seq[0][1], seq[1][0], seq[1][1]]
    if len(seq) != 4:
        raise ValueError(f"{what}: expected a box [x1, y1, x2, y2] or [[x1, y1], [x2, y2]], got {box!r}")
    return tuple(_as_int(v, what) for v in seq)  # type: ignore[return-value]


@dataclass(frozen=True)
class ReasoningRecord:
    """One step's ECoT reasoning. Lists given at construction are normalised to tuples of
    Python ints/strs (so records built from numpy values or JSON compare equal)."""

    plan: tuple[str, ...]
    subtask_reason: str
    subtask: str
    move_reason: str
    move: str
    gripper: Optional[tuple[int, int]]
    bboxes: tuple[tuple[str, Box], ...] = field(default=())
    task: Optional[str] = None

    def __post_init__(self):
        if isinstance(self.plan, str):
            raise ValueError(f"plan: expected a sequence of subtask strings, got the string {self.plan!r}")
        plan = tuple(self.plan)
        for i, p in enumerate(plan):
            if not isinstance(p, str):
                raise ValueError(f"plan[{i}]: expected a string, got {p!r}")
        object.__setattr__(self, "plan", plan)
        for name in ("subtask_reason", "subtask", "move_reason", "move"):
            v = getattr(self, name)
            if not isinstance(v, str):
                raise ValueError(f"{name}: expected a string, got {v!r}")
        if self.task is not None and not isinstance(self.task, str):
            raise ValueError(f"task: expected a string or None, got {self.task!r}")
        if self.gripper is not None:
            g = tuple(self.gripper) if not isinstance(self.gripper, (str, bytes)) else ()
            if len(g) != 2:
                raise ValueError(f"gripper: expected [x, y] or None, got {self.gripper!r}")
            object.__setattr__(self, "gripper", (_as_int(g[0], "gripper"), _as_int(g[1], "gripper")))
        items = self.bboxes.items() if isinstance(self.bboxes, dict) else self.bboxes
        boxes = []
        seen = set()
        for item in items:
            try:
                name, box = item
            except (TypeError, ValueError):
                raise ValueError(f"bboxes: expected (name, box) pairs, got {item!r}") from None
            if not isinstance(name, str):
                raise ValueError(f"bboxes: object name must be a string, got {name!r}")
            if name in seen:
                raise ValueError(f"bboxes: duplicate object name {name!r} (names must be unique; "
                                 f"suffix them, e.g. '{name} 2')")
            seen.add(name)
            boxes.append((name, _as_box(box, f"bboxes[{name!r}]")))
        object.__setattr__(self, "bboxes", tuple(boxes))
        # A tag header inside a text value would end that value when the string is parsed back
        # (the plan and the boxes are Python literals, which the parser reads whole).
        for tag, name in _TEXT_FIELD.items():
            if getattr(self, name) is not None:
                _check_no_header(getattr(self, name), name)


# --------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------


def _value_text(record: ReasoningRecord, tag: str) -> str:
    if tag == PLAN_TAG:
        return repr({str(i): p for i, p in enumerate(record.plan)})
    if tag == OBJECTS_TAG:
        return repr({name: [[b[0], b[1]], [b[2], b[3]]] for name, b in record.bboxes})
    if tag == GRIPPER_TAG:
        return repr(list(record.gripper))  # type: ignore[arg-type]
    return getattr(record, _TEXT_FIELD[tag])


def _check_no_header(text: str, what: str) -> None:
    m = _HEADER_RE.search(text) if ":" in text else None  # every tag header ends with ':'
    if m:
        raise ValueError(f"{what}: text {text!r} contains the tag header {m.group(0)!r}, which "
                         f"would make the reasoning string ambiguous; reword it (tags are upper case)")


def _present_tags(record: ReasoningRecord) -> list[str]:
    tags = [TASK_TAG] if record.task is not None else []
    tags += [t for t in TAGS if not (t == GRIPPER_TAG and record.gripper is None)]
    return tags


def tag_values(record: ReasoningRecord) -> list[tuple[str, str]]:
    """(tag, value text) for each present step, in order (TASK and GRIPPER only when set)."""
    return [(t, _value_text(record, t)) for t in _present_tags(record)]


def segments(record: ReasoningRecord) -> list[tuple[str, str]]:
    """The reasoning steps as (tag, "TAG value"); `" ".join(texts) == render(record)`."""
    return [(t, f"{t} {v}") for t, v in tag_values(record)]


def render(record: ReasoningRecord) -> str:
    """The ECoT reasoning string: "TAG value" pairs joined by single spaces."""
    return " ".join(text for _, text in segments(record))


def to_storage(record: ReasoningRecord) -> str:
    """ECoT's storage form `TAG@value@TAG@value...`."""
    return "@".join(f"{t}@{v}" for t, v in tag_values(record))


# --------------------------------------------------------------------------------------
# Parsing
# --------------------------------------------------------------------------------------


def _literal_ok(tag: str, obj: Any) -> bool:
    if tag == GRIPPER_TAG:
        return (isinstance(obj, list) and len(obj) == 2
                and all(isinstance(v, int) and not isinstance(v, bool) for v in obj))
    return isinstance(obj, dict)


def parse_pairs(text: str, sep: str = " ") -> list[tuple[str, str]]:
    """Split a reasoning string (any in-order subset of the tags) into (tag, value text).

    `sep` is " " for the rendered form and "@" for the storage form. Tags are matched in
    their known order; literal values (PLAN, VISIBLE OBJECTS, GRIPPER POSITION) end where
    the text up to the next tag is a valid Python literal, so names and plan steps holding
    tag-like text, commas, quotes or brackets still parse.
    """
    if not isinstance(text, str):
        raise ValueError(f"reasoning text must be a string, got {type(text).__name__}")
    pairs: list[tuple[str, str]] = []
    pos = 0
    remaining = list(ALL_TAGS)
    while True:
        tag = next((t for t in remaining if text.startswith(t + sep, pos)), None)
        if tag is None:
            found = text[pos:pos + 40]
            expected = ", ".join(repr(t) for t in remaining) or "end of text"
            if any(text.startswith(t + sep, pos) for t in ALL_TAGS):
                raise ValueError(f"reasoning text: tag out of order at char {pos} ({found!r}); "
                                 f"expected one of {expected}")
            raise ValueError(f"reasoning text: expected a tag header (one of {expected}) at char {pos}, "
                             f"found {found!r}")
        remaining = remaining[remaining.index(tag) + 1:]
        start = pos + len(tag) + len(sep)
        # Candidate ends: each later tag header preceded by `sep`, in text order, then the end.
        ends = sorted({m for t in remaining for m in _find_all(text, sep + t + sep, start)})
        ends.append(len(text))
        if tag in _LITERAL_TAGS:
            end = None
            for e in ends:
                try:
                    obj = ast.literal_eval(text[start:e])
                except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
                    continue
                if _literal_ok(tag, obj):
                    end = e
                    break
            if end is None:
                what = "[x, y]" if tag == GRIPPER_TAG else "a Python dict literal"
                raise ValueError(f"reasoning text: value of {tag} at char {start} is not {what}: "
                                 f"{text[start:start + 60]!r}")
        else:
            end = ends[0]
            m = _HEADER_RE.search(text, start, end)
            if m:
                raise ValueError(f"reasoning text: tag {m.group(0)!r} at char {m.start()} is out of order or "
                                 f"repeated (inside the value of {tag}); tags go in the order "
                                 f"{', '.join(ALL_TAGS)}")
        pairs.append((tag, text[start:end]))
        if end == len(text):
            return pairs
        pos = end + len(sep)


def _find_all(text: str, needle: str, start: int) -> Iterable[int]:
    i = text.find(needle, start)
    while i >= 0:
        yield i
        i = text.find(needle, i + 1)


def _record_from_pairs(pairs: Sequence[tuple[str, str]], source: str) -> ReasoningRecord:
    values = dict(pairs)
    missing = [t for t in TAGS if t not in values and t != GRIPPER_TAG]
    if missing:
        raise ValueError(f"{source}: missing tag(s) {', '.join(missing)}; a full record needs "
                         f"{', '.join(TAGS[:-1])} (GRIPPER POSITION and TASK are optional)")
    plan_d = ast.literal_eval(values[PLAN_TAG])
    if list(plan_d) != [str(i) for i in range(len(plan_d))]:
        raise ValueError(f"{source}: PLAN keys must be '0', '1', ... in order, got {list(plan_d)!r}")
    if not all(isinstance(v, str) for v in plan_d.values()):
        raise ValueError(f"{source}: PLAN values must be strings, got {plan_d!r}")
    obj_d = ast.literal_eval(values[OBJECTS_TAG])
    boxes = []
    for name, box in obj_d.items():
        ok = (isinstance(name, str) and isinstance(box, list) and len(box) == 2
              and all(isinstance(p, list) and len(p) == 2 and all(type(v) is int for v in p) for p in box))
        if not ok:
            raise ValueError(f"{source}: VISIBLE OBJECTS entries must be 'name': [[x1, y1], [x2, y2]] of "
                             f"integers, got {name!r}: {box!r}")
        boxes.append((name, (box[0][0], box[0][1], box[1][0], box[1][1])))
    gripper = tuple(ast.literal_eval(values[GRIPPER_TAG])) if GRIPPER_TAG in values else None
    return ReasoningRecord(plan=tuple(plan_d.values()), subtask_reason=values[SUBTASK_REASON_TAG],
                           subtask=values[SUBTASK_TAG], move_reason=values[MOVE_REASON_TAG],
                           move=values[MOVE_TAG], gripper=gripper, bboxes=tuple(boxes),
                           task=values.get(TASK_TAG))


def parse(text: str) -> ReasoningRecord:
    """The record of a full rendered reasoning string (inverse of `render`)."""
    return _record_from_pairs(parse_pairs(text, " "), "reasoning text")


def from_storage(text: str) -> ReasoningRecord:
    """The record of ECoT's `TAG@value@...` storage form (inverse of `to_storage`)."""
    return _record_from_pairs(parse_pairs(text, "@"), "reasoning storage text")


_BRIDGE_BOX_RE = re.compile(r"\s*(.+?)\s*\[\s*(-?[\d.]+)\s*,\s*(-?[\d.]+)\s*,\s*(-?[\d.]+)\s*,\s*(-?[\d.]+)\s*\]\s*(?:,|$)")


def parse_bridge(text: str, sep: str = " ") -> ReasoningRecord:
    """The record of a reasoning string as ECoT renders its Bridge annotations (`sep` "@" for
    its storage form): TASK first, PLAN as a sentence or numbered steps, VISIBLE OBJECTS as
    `name [x1, y1, x2, y2], ...`, GRIPPER POSITION as the current and next pixel positions
    flattened (`[x0, y0, x1, y1, ...]`; the record keeps the current one). Dict-literal PLAN and
    VISIBLE OBJECTS values (the LIBERO form) are accepted too."""
    if not isinstance(text, str):
        raise ValueError(f"reasoning text must be a string, got {type(text).__name__}")
    heads = []
    pos = 0
    for tag in ALL_TAGS:  # each header once, in order; values run to the next header
        pat = re.compile(r"(?:^|(?<=" + re.escape(sep) + r"))" + re.escape(tag) + re.escape(sep))
        m = pat.search(text, pos)
        if m:
            heads.append((tag, m.start(), m.end()))
            pos = m.end()
    if not heads or heads[0][1] != 0:
        raise ValueError(f"reasoning text: no tag header at its start: {text[:40]!r}")
    values = {}
    for i, (tag, _, vstart) in enumerate(heads):
        vend = heads[i + 1][1] - len(sep) if i + 1 < len(heads) else len(text)
        values[tag] = text[vstart:max(vstart, vend)].strip()
    missing = [t for t in TAGS if t not in values and t != GRIPPER_TAG]
    if missing:
        raise ValueError(f"Bridge reasoning text: missing tag(s) {', '.join(missing)}")
    objects = values[OBJECTS_TAG]
    names, boxes = [], []
    try:
        lit = ast.literal_eval(objects) if objects.startswith("{") else None
    except (ValueError, SyntaxError):
        lit = None
    if isinstance(lit, dict):
        for name, box in lit.items():
            names.append(str(name))
            boxes.append(_rounded(box))
    elif objects:
        rest = objects
        while rest.strip():
            m = _BRIDGE_BOX_RE.match(rest)
            if not m:
                raise ValueError(f"Bridge reasoning text: VISIBLE OBJECTS should be 'name [x1, y1, x2, y2], ...', "
                                 f"cannot read {rest[:60]!r}")
            names.append(m.group(1))
            boxes.append(_rounded([float(m.group(k)) for k in range(2, 6)]))
            rest = rest[m.end():]
    gripper = None
    if values.get(GRIPPER_TAG):
        try:
            g = ast.literal_eval(values[GRIPPER_TAG])
        except (ValueError, SyntaxError):
            g = None
        if not isinstance(g, (list, tuple)) or len(g) < 2 or len(g) % 2:
            raise ValueError(f"Bridge reasoning text: GRIPPER POSITION should be [x, y, ...] pixel pairs, got "
                             f"{values[GRIPPER_TAG][:60]!r}")
        gripper = tuple(_rounded(list(g[:2])))
    return ReasoningRecord(plan=_plan_from_json(values[PLAN_TAG], "Bridge reasoning text"),
                           subtask_reason=values[SUBTASK_REASON_TAG], subtask=values[SUBTASK_TAG],
                           move_reason=values[MOVE_REASON_TAG], move=values[MOVE_TAG], gripper=gripper,
                           bboxes=tuple(zip(_unique_names(names), boxes)), task=values.get(TASK_TAG) or None)


def parse_any(text: str) -> ReasoningRecord:
    """A reasoning string in any form users' data holds: ours (`parse`), ECoT's storage form
    `TAG@value@...` (`from_storage`), or ECoT's Bridge rendering (`parse_bridge`, either
    separator). ValueError naming the first form's complaint if none reads it."""
    first = None
    for fn in (parse, from_storage, parse_bridge, lambda t: parse_bridge(t, "@")):
        try:
            return fn(text)
        except ValueError as e:
            first = first or e
    raise ValueError(f"reasoning text in none of the known forms (ours, ECoT's TAG@value storage, ECoT's "
                     f"Bridge rendering): {first}")


# --------------------------------------------------------------------------------------
# Annotation JSON layouts
# --------------------------------------------------------------------------------------


def _plan_from_json(plan: Any, what: str) -> tuple[str, ...]:
    if isinstance(plan, str):
        if not plan.strip():
            return ()
        try:
            lit = ast.literal_eval(plan)
        except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
            lit = None
        if isinstance(lit, (dict, list, tuple)):
            plan = lit
        else:
            # "1. move to x 2. grasp x" -> steps; otherwise the sentence is one step.
            parts = [p.strip() for p in re.split(r"(?:^|\s)\d+[.)]\s+", plan) if p.strip()]
            return tuple(parts) if len(parts) >= 2 else (plan.strip(),)
    if isinstance(plan, dict):
        try:
            keys = sorted(plan, key=lambda k: int(k))
        except (TypeError, ValueError):
            raise ValueError(f"{what}: plan keys must be step numbers, got {list(plan)!r}") from None
        return tuple(str(plan[k]) for k in keys)
    if isinstance(plan, (list, tuple)):
        return tuple(str(p) for p in plan)
    raise ValueError(f"{what}: plan must be a dict {{'0': ...}}, a list or a string, got {plan!r}")


def to_libero_json(record: ReasoningRecord) -> dict:
    """The LIBERO (ECoT-Lite) annotation layout of one step."""
    d = {
        "plan": {str(i): p for i, p in enumerate(record.plan)},
        "subtask": record.subtask,
        "subtask_reasoning": record.subtask_reason,
        "movement": record.move,
        "movement_reasoning": record.move_reason,
        "bboxes": {name: [[b[0], b[1]], [b[2], b[3]]] for name, b in record.bboxes},
        "gripper_position": list(record.gripper) if record.gripper is not None else None,
    }
    if record.task is not None:
        d["task"] = record.task
    return d


def from_libero_json(d: dict) -> ReasoningRecord:
    """A record from the LIBERO annotation layout (accepts `objects` for `bboxes` and
    `gripper` for `gripper_position`; both optional)."""
    if not isinstance(d, dict):
        raise ValueError(f"LIBERO reasoning entry must be a dict, got {type(d).__name__}")
    need = ("plan", "subtask", "subtask_reasoning", "movement", "movement_reasoning")
    missing = [k for k in need if k not in d]
    if missing:
        raise ValueError(f"LIBERO reasoning entry is missing key(s) {', '.join(missing)}; "
                         f"it has {', '.join(map(str, d)) or 'no keys'}")
    boxes = d.get("bboxes") or d.get("objects") or {}
    if not isinstance(boxes, dict):
        raise ValueError(f"LIBERO reasoning entry: bboxes must map name -> [[x1, y1], [x2, y2]], got {boxes!r}")
    gripper = d.get("gripper_position")
    if gripper is None:
        gripper = d.get("gripper")
    # Pixel coordinates may be given as floats (a box centre, a projected point): rounded, as
    # the Bridge layout's are.
    w = "LIBERO reasoning entry"
    return ReasoningRecord(plan=_plan_from_json(d["plan"], w),
                           subtask_reason=_json_text(d, "subtask_reasoning", w), subtask=_json_text(d, "subtask", w),
                           move_reason=_json_text(d, "movement_reasoning", w), move=_json_text(d, "movement", w),
                           gripper=_rounded(gripper), bboxes=tuple((k, _rounded(v)) for k, v in boxes.items()),
                           task=d.get("task"))


LIBERO_TEXT_KEYS = ("subtask", "subtask_reasoning", "movement", "movement_reasoning")
LIBERO_REQUIRED_KEYS = ("plan",) + LIBERO_TEXT_KEYS


class FieldError(ValueError):
    """A LIBERO-layout entry that `from_libero_json` refuses: `field` is where inside the entry
    (a JSON path such as `["bboxes"]["cup"]`, "" for the entry itself), `problem` what is wrong."""

    def __init__(self, field: str, problem: str):
        super().__init__(f"{field}: {problem}" if field else problem)
        self.field = field
        self.problem = problem


def json_type(v: Any) -> str:
    """How a JSON value's type is named in messages: 'an object', 'a list', 'a string', ..."""
    if isinstance(v, dict):
        return "an object"
    if isinstance(v, (list, tuple)):
        return "a list"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, numbers.Number):
        return "a number"
    if v is None:
        return "null"
    return type(v).__name__


def _short(v: Any, n: int = 60) -> str:
    r = repr(v)
    return r if len(r) <= n else r[:n - 3] + "..."


def _is_int_pair(p: Any) -> bool:
    return type(p) is list and len(p) == 2 and type(p[0]) is int and type(p[1]) is int


def check_libero_json(d: Any) -> None:
    """Raise `FieldError` (naming the field) unless `from_libero_json(d)` accepts `d`.

    Fast for the form `to_libero_json` writes (type checks, no record built), so a dataset's
    whole reasoning.json can be checked when it is opened; other accepted spellings (float
    pixel coordinates, flat boxes, a plan given as a string) are checked by converting them
    exactly as `from_libero_json` does."""
    if not isinstance(d, dict):
        raise FieldError("", f"expected an object with the reasoning fields ({', '.join(LIBERO_REQUIRED_KEYS)}), "
                             f"got {json_type(d)}")
    missing = [k for k in LIBERO_REQUIRED_KEYS if k not in d]
    if missing:
        raise FieldError("", f"missing field(s) {', '.join(missing)}; it has {', '.join(map(str, d)) or 'no fields'}")
    for key in LIBERO_TEXT_KEYS + ("task",):
        v = d.get(key)
        if key == "task" and v is None:
            continue
        if not isinstance(v, str):
            raise FieldError(f'["{key}"]', f"expected a string{' or null' if key == 'task' else ''}, "
                                           f"got {json_type(v)} {_short(v)}")
        m = _HEADER_RE.search(v) if ":" in v else None  # every tag header ends with ':'
        if m:
            raise FieldError(f'["{key}"]', f"text {_short(v)} contains the tag header {m.group(0)!r}, which "
                                           f"would make the reasoning string ambiguous")
    plan = d["plan"]
    if isinstance(plan, dict):
        try:
            [int(k) for k in plan]
        except (TypeError, ValueError):
            raise FieldError('["plan"]', f'keys must be step numbers ("0", "1", ...), got {_short(list(plan))}') from None
    elif isinstance(plan, str):
        try:
            _plan_from_json(plan, "plan")
        except ValueError as e:
            raise FieldError('["plan"]', str(e)) from None
    elif not isinstance(plan, (list, tuple)):
        raise FieldError('["plan"]', f'expected an object {{"0": step, ...}}, a list or a string, got '
                                     f"{json_type(plan)} {_short(plan)}")
    box_key = "bboxes" if d.get("bboxes") else "objects" if d.get("objects") else None
    if box_key is not None:
        boxes = d[box_key]
        if not isinstance(boxes, dict):
            raise FieldError(f'["{box_key}"]', f"expected an object mapping object names to boxes "
                                               f"[[x1, y1], [x2, y2]], got {json_type(boxes)} {_short(boxes)}")
        for name, box in boxes.items():
            if not isinstance(name, str):
                raise FieldError(f'["{box_key}"]', f"object names must be strings, got {name!r}")
            if type(box) is list and len(box) == 2 and _is_int_pair(box[0]) and _is_int_pair(box[1]):
                continue
            try:
                _as_box(_rounded(box), "box")
            except (ValueError, TypeError):
                raise FieldError(f'["{box_key}"][{_json_key(name)}]',
                                 f"expected a box [[x1, y1], [x2, y2]] of pixel coordinates, got {_short(box)}") from None
    g_key = "gripper_position" if d.get("gripper_position") is not None else "gripper"
    gripper = d.get(g_key)
    if gripper is not None and not _is_int_pair(gripper):
        g = _rounded(gripper)
        try:
            if not (isinstance(g, (list, tuple)) and len(g) == 2):
                raise ValueError
            _as_int(g[0], "gripper"), _as_int(g[1], "gripper")
        except (ValueError, TypeError):
            raise FieldError(f'["{g_key}"]', f"expected pixel coordinates [x, y] or null, got "
                                             f"{_short(gripper)}") from None


def _json_key(name: str) -> str:
    """A JSON object key as a path element: `"name"` (double quotes, escaped)."""
    return json.dumps(name, ensure_ascii=False)


def _json_text(d: dict, key: str, what: str) -> str:
    """A text field of an annotation entry: a string (null, numbers and lists are refused rather
    than stored as 'None' or "['move', 'left']")."""
    v = d[key]
    if not isinstance(v, str):
        raise ValueError(f"{what}: {key} must be a string, got {v!r}")
    return v


def _rounded(v: Any) -> Any:
    """Numbers (nested in lists) rounded to the nearest integer; anything else as it is (the
    record's checks then name what is wrong)."""
    if isinstance(v, bool):
        return v
    if isinstance(v, numbers.Real) and math.isfinite(float(v)):
        return int(round(float(v)))
    if isinstance(v, (list, tuple)):
        return [_rounded(x) for x in v]
    return v


def _unique_names(names: Sequence[str]) -> list[str]:
    """Suffix repeated names: ['cup', 'cup'] -> ['cup', 'cup 2']. Names given once keep their
    name, so ['cup', 'cup', 'cup 2'] -> ['cup', 'cup 3', 'cup 2']."""
    taken = set(names)
    out, seen = [], set()
    for n in names:
        if n not in seen:
            seen.add(n)
            out.append(n)
            continue
        k = 2
        while f"{n} {k}" in taken:
            k += 1
        taken.add(f"{n} {k}")
        out.append(f"{n} {k}")
    return out


def from_bridge_json(reasoning_step: dict, features: dict, step: int) -> ReasoningRecord:
    """A record from ECoT's Bridge layout: the step's `reasoning` entry plus the episode's
    `features` (per-step `gripper_position`, `bboxes` as [score, name, [x1, y1, x2, y2]],
    `move_primitive`). Box coordinates are rounded to pixels; repeated object names get a
    numeric suffix (' 2', ' 3', ...) so that names stay unique."""
    if not isinstance(reasoning_step, dict):
        raise ValueError(f"Bridge reasoning step {step}: expected a dict, got {type(reasoning_step).__name__}")
    features = features or {}
    need = ("plan", "subtask", "subtask_reason", "move_reason")
    missing = [k for k in need if k not in reasoning_step]
    if missing:
        raise ValueError(f"Bridge reasoning step {step} is missing key(s) {', '.join(missing)}")
    move = reasoning_step.get("move")
    if move is None:
        prims = features.get("move_primitive") or []
        if step >= len(prims):
            raise ValueError(f"Bridge reasoning step {step} has no 'move' and features.move_primitive "
                             f"has only {len(prims)} entries")
        move = prims[step]
    grippers = features.get("gripper_position") or []
    gripper = None
    if step < len(grippers) and grippers[step] is not None:
        gripper = tuple(int(round(float(v))) for v in grippers[step][:2])
    all_boxes = features.get("bboxes") or []
    step_boxes = all_boxes[step] if step < len(all_boxes) and all_boxes[step] else []
    names, boxes = [], []
    for entry in step_boxes:
        try:
            _score, name, box = entry
            box = tuple(int(round(float(v))) for v in box)
        except (TypeError, ValueError):
            raise ValueError(f"Bridge features.bboxes[{step}]: expected [score, name, [x1, y1, x2, y2]], "
                             f"got {entry!r}") from None
        names.append(str(name).strip())
        boxes.append(box)
    task = reasoning_step.get("task")
    w = f"Bridge reasoning step {step}"
    return ReasoningRecord(plan=_plan_from_json(reasoning_step["plan"], w),
                           subtask_reason=_json_text(reasoning_step, "subtask_reason", w),
                           subtask=_json_text(reasoning_step, "subtask", w),
                           move_reason=_json_text(reasoning_step, "move_reason", w),
                           move=_json_text({"move": move}, "move", w),
                           gripper=gripper, bboxes=tuple(zip(_unique_names(names), boxes)),
                           task=None if task is None else str(task))
