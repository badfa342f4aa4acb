"""A complete design: its derivation, canonical id and compiled morphology, saved as JSON.

The JSON file (format ``nlimb-design``, version 1) holds the grammar's name and fingerprint, the
rules applied as (path, rule) pairs, the canonical id, and the compiled morphology, so it can
be simulated and exported without the grammar file.
"""

from __future__ import annotations

import json
from pathlib import Path

from ..files import write_atomic
from .errors import GrammarError
from .morphology import Morphology, compile_tree

FORMAT = "nlimb-design"
VERSION = 1


class Design:
    """A robot from a grammar. ``id`` is canonical: the same robot always gets the same id."""

    def __init__(self, morphology: Morphology, derivation=(), grammar_name: str | None = None, grammar_fingerprint: str | None = None):
        self.morphology = morphology
        self.derivation: tuple[tuple[str, str], ...] = tuple(derivation)
        self.grammar_name = grammar_name
        self.grammar_fingerprint = grammar_fingerprint
        self.id = morphology.canonical_id()

    @classmethod
    def from_partial(cls, pd) -> "Design":
        # Parents are always expanded before the elements they create, and a created element's
        # path extends its creator's: sorting by (depth, path) is a valid, order-free replay order.
        derivation = sorted(pd.derivation, key=lambda pr: (pr[0].count("/"), pr[0]))
        return cls(compile_tree(pd.root, pd.grammar.library), derivation, pd.grammar.name, pd.grammar.fingerprint)

    @classmethod
    def from_derivation(cls, grammar, derivation) -> "Design":
        """Replay (path, rule name) pairs in the grammar."""
        pd = grammar.start_design()
        for path, rule in derivation:
            pd.apply_path(path, rule)
        return pd.to_design()

    def __eq__(self, other):
        return isinstance(other, Design) and other.id == self.id

    def __hash__(self):
        return hash(self.id)

    def __repr__(self):
        m = self.morphology
        return f"Design({self.id}, {m.num_bodies} bodies, {m.num_dofs} dofs, {m.total_mass:.2f} kg)"

    def describe(self) -> str:
        """A one-line human description: parts and joints along the tree."""
        m = self.morphology
        parts = {}
        for p in m.body_part:
            parts[p] = parts.get(p, 0) + 1
        joints = {}
        for j in m.body_joint[1:]:
            joints[j] = joints.get(j, 0) + 1
        def fmt(d):
            return ", ".join(f"{v}x {k}" for k, v in d.items())
        return (f"{m.num_bodies} bodies ({fmt(parts)}); {m.num_dofs} dofs in {sum(joints.values())} joints "
                f"({fmt(joints)})")

    # ---- JSON -----------------------------------------------------------------------------
    def to_json(self) -> str:
        return json.dumps(
            {
                "format": FORMAT,
                "version": VERSION,
                "id": self.id,
                "grammar": self.grammar_name,
                "grammar_fingerprint": self.grammar_fingerprint,
                "derivation": [list(p) for p in self.derivation],
                "morphology": self.morphology.to_dict(),
            },
            indent=1,
        )

    @classmethod
    def from_json(cls, text: str, grammar=None, source: str = "design") -> "Design":
        """Load a design. With ``grammar``, the derivation is replayed and must give the same robot."""
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise GrammarError(f"not valid JSON: {e.msg} at line {e.lineno}", file=source) from None
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise GrammarError(f"not an nlimb design file (expected \"format\": \"{FORMAT}\")", file=source)
        if data.get("version") != VERSION:
            raise GrammarError(f"unsupported design format version {data.get('version')!r} (this nlimb reads {VERSION})", file=source)
        for key in ("id", "derivation", "morphology"):
            if key not in data:
                raise GrammarError("missing field", file=source, field=key)
        for key in ("grammar", "grammar_fingerprint"):
            if not isinstance(data.get(key), (str, type(None))):
                raise GrammarError("must be a string or null", file=source, field=key)
        derivation = data["derivation"]
        if not isinstance(derivation, list) or not all(
            isinstance(p, list) and len(p) == 2 and all(isinstance(s, str) for s in p) for p in derivation
        ):
            raise GrammarError("must be a list of [path, rule] string pairs", file=source, field="derivation")
        design = cls(Morphology.from_dict(data["morphology"], source), [tuple(p) for p in derivation], data.get("grammar"), data.get("grammar_fingerprint"))
        if data.get("id") != design.id:
            raise GrammarError(f"id {data.get('id')!r} does not match the morphology (expected {design.id}); the file was edited or is corrupt", file=source, field="id")
        if grammar is not None:
            try:
                replayed = cls.from_derivation(grammar, design.derivation)
            except GrammarError as e:
                raise GrammarError(f"derivation does not replay in grammar '{grammar.name}': {e}", file=source) from None
            if replayed.id != design.id:
                raise GrammarError(f"derivation gives design {replayed.id} in grammar '{grammar.name}', not {design.id}", file=source)
        return design

    def save(self, path: str | Path):
        """Write the JSON atomically (a temporary file, then rename)."""
        write_atomic(path, self.to_json())

    @classmethod
    def load(cls, path: str | Path, grammar=None) -> "Design":
        try:
            text = Path(path).read_text()
        except FileNotFoundError:
            raise GrammarError("file not found", file=str(path)) from None
        except (OSError, UnicodeDecodeError) as e:
            raise GrammarError(f"cannot read: {e}", file=str(path)) from None
        return cls.from_json(text, grammar, source=str(path))
