"""Graph grammars of robot designs: load, validate, count, sample and compile (no simulator).

>>> from nlimb.grammar import load_grammar
>>> g = load_grammar("hexapod")
>>> g.count()
5992704
>>> design = g.sample(seed=0)
"""

from .derivation import PartialDesign
from .design import Design
from .errors import GrammarError
from .grammar import Grammar, Rule, Sizes, load_grammar
from .library import Capsule, Hinge, Joint, Library, Part, load_library
from .morphology import Morphology

__all__ = [
    "Capsule", "Design", "Grammar", "GrammarError", "Hinge", "Joint", "Library", "Morphology",
    "Part", "PartialDesign", "Rule", "Sizes", "load_grammar", "load_library",
]
