"""BVH read/write: hierarchy, channels, frames — nothing else.

``read(path) -> Clip`` parses any BVH file (arbitrary hierarchy, End Sites, any channel count and
order, tabs/CRLF/extra whitespace) and refuses malformed ones with a ``BvhError`` that names the
file, the problem and the line. ``write(clip, path)`` writes atomically; read → write → read gives
the same hierarchy and channel order, and values within 1e-6 (written with six decimals).
"""

from __future__ import annotations

import dataclasses
import os
import re
from pathlib import Path

import numpy as np

from gesture_jax.errors import BvhError
from gesture_jax.fileio import atomic_path

#: Canonical channel names, keyed by their lower-case spelling (files vary in case).
CHANNEL_NAMES = {
    name.lower(): name
    for name in ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
}
_KEYWORDS = {"ROOT", "JOINT", "End", "OFFSET", "CHANNELS", "{", "}", "MOTION"}
_FRAMES_RE = re.compile(r"^Frames\s*:\s*(\S+)$", re.IGNORECASE)
_FRAME_TIME_RE = re.compile(r"^Frame\s+Time\s*:\s*(\S+)$", re.IGNORECASE)


@dataclasses.dataclass(frozen=True)
class Joint:
    """One node of the hierarchy in file order. End Sites have no channels."""

    name: str  # End Sites are named after their parent: "LeftHand_End"
    parent: int  # index into Clip.joints; -1 for the root
    offset: np.ndarray  # (3,) float64, in the file's units
    channels: tuple[str, ...]  # e.g. ("Zrotation", "Xrotation", "Yrotation"); () for End Sites
    is_end_site: bool = False


@dataclasses.dataclass(frozen=True)
class Clip:
    """A parsed BVH file: skeleton plus per-frame channel values (degrees / file units)."""

    joints: tuple[Joint, ...]
    frame_time: float  # seconds per frame
    values: np.ndarray  # (T, C) float64, columns in file channel order

    def __post_init__(self):
        values = np.asarray(self.values, dtype=np.float64)
        if values.ndim != 2 or values.shape[1] != self.num_channels:
            raise ValueError(
                f"values must have shape (T, {self.num_channels}) for this skeleton, got "
                f"{values.shape}"
            )
        if not (np.isfinite(self.frame_time) and self.frame_time > 0):
            raise ValueError(f"frame_time must be positive and finite, got {self.frame_time}")
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "joints", tuple(self.joints))

    @property
    def joint_names(self) -> list[str]:
        return [j.name for j in self.joints]

    @property
    def parents(self) -> np.ndarray:
        return np.array([j.parent for j in self.joints], dtype=np.int64)

    @property
    def offsets(self) -> np.ndarray:
        return np.stack([np.asarray(j.offset, dtype=np.float64) for j in self.joints])

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    @property
    def num_frames(self) -> int:
        return int(self.values.shape[0])

    @property
    def num_channels(self) -> int:
        """Total number of channels, i.e. values per frame."""
        return sum(len(j.channels) for j in self.joints)

    @property
    def channel_starts(self) -> np.ndarray:
        """Column of each joint's first channel in ``values`` (End Sites: where they would
        start)."""
        counts = np.array([len(j.channels) for j in self.joints], dtype=np.int64)
        return np.concatenate([[0], np.cumsum(counts)[:-1]])

    def joint_index(self, name: str) -> int:
        """Index of the node called ``name`` (KeyError if there is none)."""
        for i, joint in enumerate(self.joints):
            if joint.name == name:
                return i
        raise KeyError(name)

    def with_values(self, values: np.ndarray, frame_time: float | None = None) -> Clip:
        """The same skeleton with new per-frame values (and optionally a new frame time)."""
        return Clip(self.joints, self.frame_time if frame_time is None else frame_time, values)

    def same_skeleton(self, other: Clip, atol: float = 1e-4) -> list[str]:
        """Human-readable differences between the two skeletons; empty when they match.

        Compares node count, names, parents, End Site flags, channels (names and order) and
        offsets (within ``atol`` file units). Used to refuse motion meant for another skeleton.
        """
        if len(self.joints) != len(other.joints):
            diffs = [f"node count differs: {len(self.joints)} vs {len(other.joints)}"]
            mine, theirs = set(self.joint_names), set(other.joint_names)
            if mine - theirs:
                diffs.append(f"only in the first: {', '.join(sorted(mine - theirs))}")
            if theirs - mine:
                diffs.append(f"only in the second: {', '.join(sorted(theirs - mine))}")
            return diffs
        diffs = []
        for i, (a, b) in enumerate(zip(self.joints, other.joints)):
            label = f"node {i} '{a.name}'"
            if a.name != b.name:
                diffs.append(f"node {i}: name '{a.name}' vs '{b.name}'")
            pa = "(root)" if a.parent < 0 else self.joints[a.parent].name
            pb = "(root)" if b.parent < 0 else other.joints[b.parent].name
            if a.parent != b.parent or pa != pb:
                diffs.append(f"{label}: parent {pa} vs {pb}")
            if a.is_end_site != b.is_end_site:
                diffs.append(f"{label}: End Site {a.is_end_site} vs {b.is_end_site}")
            if a.channels != b.channels:
                diffs.append(
                    f"{label}: channels {' '.join(a.channels) or '(none)'} vs "
                    f"{' '.join(b.channels) or '(none)'}"
                )
            oa, ob = np.asarray(a.offset, np.float64), np.asarray(b.offset, np.float64)
            if not np.allclose(oa, ob, rtol=0.0, atol=atol):
                diffs.append(f"{label}: offset {_fmt3(oa)} vs {_fmt3(ob)}")
        return diffs


def _fmt3(v: np.ndarray) -> str:
    return "(" + ", ".join(f"{x:.6g}" for x in v) + ")"


class _Node:
    """Mutable node while parsing."""

    def __init__(self, name: str, parent: int, is_end_site: bool, line: int):
        self.name, self.parent, self.is_end_site, self.line = name, parent, is_end_site, line
        self.offset: np.ndarray | None = None
        self.channels: tuple[str, ...] | None = None


def _decode(path: Path) -> str:
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise BvhError(path, f"cannot read file ({e.strerror or e})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    return text.lstrip("\ufeff")


def _number(path: Path, token: str, line: int, what: str) -> float:
    try:
        x = float(token)
    except ValueError:
        raise BvhError(path, f"line {line}: {what} is not a number: {token!r}") from None
    if not np.isfinite(x):
        raise BvhError(path, f"line {line}: {what} is not finite: {token!r}")
    return x


def _parse_hierarchy(path: Path, lines: list[str]) -> tuple[list[_Node], int]:
    """Parse HIERARCHY up to MOTION; return the nodes and the index of the MOTION line."""
    end = next(
        (i for i, line in enumerate(lines) if line.split()[:1] == ["MOTION"]), len(lines) - 1
    )
    tokens = [(tok, i + 1) for i, line in enumerate(lines[: end + 1]) for tok in line.split()]
    if not tokens:
        raise BvhError(path, "empty file")
    if tokens[0][0].upper() != "HIERARCHY":
        raise BvhError(path, f"line {tokens[0][1]}: expected HIERARCHY, found {tokens[0][0]!r}")
    nodes: list[_Node] = []
    stack: list[int] = []  # open nodes, innermost last
    pos = 1

    def take(what: str) -> tuple[str, int]:
        nonlocal pos
        if pos >= len(tokens):
            raise BvhError(path, f"line {tokens[-1][1]}: file ends while reading {what}")
        pos += 1
        return tokens[pos - 1]

    def open_node(name: str, parent: int, is_end_site: bool, line: int) -> None:
        brace, bline = take("'{'")
        if brace != "{":
            raise BvhError(path, f"line {bline}: expected '{{' after {name!r}, found {brace!r}")
        nodes.append(_Node(name, parent, is_end_site, line))
        stack.append(len(nodes) - 1)

    while True:
        if pos >= len(tokens):
            if stack:
                raise BvhError(
                    path,
                    f"line {tokens[-1][1]}: unbalanced braces: file ends inside "
                    f"{nodes[stack[-1]].name!r} (opened on line {nodes[stack[-1]].line})",
                )
            raise BvhError(path, f"line {tokens[-1][1]}: missing MOTION section")
        tok, line = take("the hierarchy")
        top = nodes[stack[-1]] if stack else None
        if tok in ("ROOT", "JOINT"):
            if tok == "ROOT" and stack:
                raise BvhError(path, f"line {line}: ROOT inside {top.name!r} (missing '}}'?)")
            if tok == "JOINT" and (top is None or top.is_end_site):
                where = "outside any ROOT" if top is None else f"inside End Site of {top.name!r}"
                raise BvhError(path, f"line {line}: JOINT {where} (unbalanced braces?)")
            name_parts = []
            while pos < len(tokens) and tokens[pos][1] == line and tokens[pos][0] != "{":
                name_parts.append(tokens[pos][0])
                pos += 1
            if not name_parts:
                raise BvhError(path, f"line {line}: {tok} without a name")
            open_node(" ".join(name_parts), stack[-1] if stack else -1, False, line)
        elif tok == "End":
            site, sline = take("'End Site'")
            if site != "Site":
                raise BvhError(path, f"line {sline}: expected 'End Site', found 'End {site}'")
            if top is None or top.is_end_site:
                raise BvhError(path, f"line {line}: End Site outside a joint (unbalanced braces?)")
            open_node("", stack[-1], True, line)
        elif tok == "OFFSET":
            if top is None:
                raise BvhError(path, f"line {line}: OFFSET outside a joint")
            if top.offset is not None:
                raise BvhError(path, f"line {line}: second OFFSET for {top.name or 'End Site'!r}")
            vals = []
            for _ in range(3):
                t, tline = take("OFFSET")
                vals.append(_number(path, t, tline, "OFFSET value"))
            top.offset = np.array(vals, dtype=np.float64)
        elif tok == "CHANNELS":
            if top is None or top.is_end_site:
                raise BvhError(path, f"line {line}: CHANNELS outside a joint (End Sites have none)")
            if top.channels is not None:
                raise BvhError(path, f"line {line}: second CHANNELS for {top.name!r}")
            t, tline = take("CHANNELS count")
            if not t.isdigit():
                raise BvhError(path, f"line {tline}: channel count is not a whole number: {t!r}")
            count, chans = int(t), []
            for k in range(count):
                t, tline = take("channel names")
                if t in _KEYWORDS:
                    raise BvhError(
                        path, f"line {line}: CHANNELS {count} lists only {k} channel names"
                    )
                canon = CHANNEL_NAMES.get(t.lower())
                if canon is None:
                    raise BvhError(path, f"line {tline}: unknown channel name {t!r}")
                if canon in chans:
                    raise BvhError(
                        path, f"line {tline}: channel {canon} listed twice for {top.name!r}"
                    )
                chans.append(canon)
            top.channels = tuple(chans)
        elif tok == "}":
            if top is None:
                raise BvhError(
                    path, f"line {line}: unbalanced braces: '}}' without a matching '{{'"
                )
            if top.offset is None:
                raise BvhError(path, f"line {line}: {top.name or 'End Site'!r} has no OFFSET")
            stack.pop()
        elif tok == "MOTION":
            if stack:
                raise BvhError(
                    path,
                    f"line {line}: unbalanced braces: {len(stack)} node(s) not closed "
                    f"before MOTION (innermost {top.name or 'End Site'!r})",
                )
            if not nodes:
                raise BvhError(path, f"line {line}: no ROOT before MOTION")
            return nodes, line - 1
        else:
            raise BvhError(path, f"line {line}: unexpected {tok!r} in hierarchy")


def _name_end_sites(nodes: list[_Node]) -> None:
    """Name each End Site after its parent ("Hand_End", then "Hand_End1", ...), avoiding clashes."""
    used = {n.name for n in nodes if not n.is_end_site}
    for node in nodes:
        if node.is_end_site:
            base = f"{nodes[node.parent].name}_End"
            name, k = base, 0
            while name in used:
                k += 1
                name = f"{base}{k}"
            node.name = name
            used.add(name)


def _parse_motion(
    path: Path, lines: list[str], start: int, num_channels: int
) -> tuple[float, np.ndarray]:
    """Parse ``Frames:``, ``Frame Time:`` and the frame lines after the MOTION line ``start``."""
    body = [(i + 1, line.strip()) for i, line in enumerate(lines[start + 1 :], start=start + 1)]
    body = [(n, s) for n, s in body if s]
    if not body:
        raise BvhError(path, f"line {start + 1}: missing 'Frames:' line after MOTION")
    n, s = body[0]
    m = _FRAMES_RE.match(s)
    if not m:
        raise BvhError(path, f"line {n}: expected 'Frames: N', found {s!r}")
    if not m.group(1).isdigit():
        raise BvhError(path, f"line {n}: frame count is not a whole number: {m.group(1)!r}")
    num_frames = int(m.group(1))
    if len(body) < 2 or not _FRAME_TIME_RE.match(body[1][1]):
        where = body[1][0] if len(body) > 1 else n
        raise BvhError(path, f"line {where}: missing 'Frame Time:' line after 'Frames:'")
    n, s = body[1]
    frame_time = _number(path, _FRAME_TIME_RE.match(s).group(1), n, "Frame Time")
    if frame_time <= 0:
        raise BvhError(path, f"line {n}: Frame Time must be positive, got {frame_time}")
    frames = body[2:]
    if num_channels == 0:  # nothing to read per frame
        return frame_time, np.zeros((num_frames, 0))
    flat: list[str] = []
    for n, s in frames:
        toks = s.split()
        if len(toks) != num_channels:
            raise BvhError(
                path,
                f"line {n}: expected {num_channels} values per frame "
                f"(the hierarchy's channel count), found {len(toks)}",
            )
        flat.extend(toks)
    if len(frames) != num_frames:
        last = frames[-1][0] if frames else body[1][0]
        problem = "truncated motion section" if len(frames) < num_frames else "too many frames"
        raise BvhError(
            path,
            f"line {last}: {problem}: 'Frames:' says {num_frames}, found {len(frames)} frame lines",
        )
    try:
        values = np.array(list(map(float, flat)), dtype=np.float64)
        ok = bool(np.all(np.isfinite(values)))
    except ValueError:
        ok = False
    if not ok:  # slow path: find the offending line for the message
        values = np.array(
            [_number(path, t, n, "frame value") for n, s in frames for t in s.split()]
        )
    return frame_time, values.reshape(num_frames, num_channels)


def read(path: str | os.PathLike) -> Clip:
    """Parse a BVH file into a ``Clip``; raise ``BvhError`` (file, line, problem) if malformed."""
    path = Path(path)
    lines = _decode(path).splitlines()
    nodes, motion_line = _parse_hierarchy(path, lines)
    _name_end_sites(nodes)
    joints = tuple(
        Joint(
            name=n.name,
            parent=n.parent,
            offset=n.offset,
            channels=() if n.channels is None else n.channels,
            is_end_site=n.is_end_site,
        )
        for n in nodes
    )
    num_channels = sum(len(j.channels) for j in joints)
    frame_time, values = _parse_motion(path, lines, motion_line, num_channels)
    return Clip(joints=joints, frame_time=frame_time, values=values)


def _hierarchy_lines(clip: Clip) -> list[str]:
    """HIERARCHY section; joints must be in depth-first file order (as ``read`` returns them)."""
    out = ["HIERARCHY"]
    open_stack: list[int] = []
    for i, joint in enumerate(clip.joints):
        while open_stack and open_stack[-1] != joint.parent:
            open_stack.pop()
            out.append("\t" * len(open_stack) + "}")
        if joint.parent >= 0 and not open_stack:
            raise ValueError(
                f"joint {i} {joint.name!r}: parent {joint.parent} is not an open ancestor "
                "(joints must be in depth-first file order)"
            )
        if joint.parent >= 0 and clip.joints[joint.parent].is_end_site:
            raise ValueError(f"joint {i} {joint.name!r}: an End Site cannot have children")
        if joint.is_end_site and (joint.parent < 0 or joint.channels):
            raise ValueError(f"End Site {i} {joint.name!r} needs a parent and no channels")
        if not joint.is_end_site and (
            not joint.name.strip() or "\n" in joint.name or "{" in joint.name
        ):
            raise ValueError(f"joint {i}: name {joint.name!r} cannot be written to BVH")
        ind = "\t" * len(open_stack)
        if joint.is_end_site:
            out.append(f"{ind}End Site")
        else:
            out.append(f"{ind}{'ROOT' if joint.parent < 0 else 'JOINT'} {joint.name}")
        out.append(f"{ind}{{")
        off = np.asarray(joint.offset, dtype=np.float64)
        out.append(f"{ind}\tOFFSET {off[0]:.6f} {off[1]:.6f} {off[2]:.6f}")
        if not joint.is_end_site:
            out.append(
                f"{ind}\tCHANNELS {len(joint.channels)}" + "".join(f" {c}" for c in joint.channels)
            )
        open_stack.append(i)
    while open_stack:
        open_stack.pop()
        out.append("\t" * len(open_stack) + "}")
    return out


def write(clip: Clip, path: str | os.PathLike) -> None:
    """Write ``clip`` as BVH atomically (values with six decimals, exact frame time)."""
    if not np.all(np.isfinite(clip.values)):
        raise ValueError("clip values contain NaN or infinity")
    lines = _hierarchy_lines(clip)
    lines += ["MOTION", f"Frames: {clip.num_frames}", f"Frame Time: {float(clip.frame_time)!r}"]
    if clip.num_channels:
        row = " ".join(["%.6f"] * clip.num_channels)
        lines += [row % tuple(r) for r in clip.values.tolist()]
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
