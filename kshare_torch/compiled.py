"""The compiled side of the library: generic functions that dispatch on a table's class, and
the compiled twins of the random streams (`kshare_torch.rng`).

The fused engine's kernel (trainers/fused/kernel.py) is written once, for every learner. At
each part of the tick it calls a *generic* (`values`, `learn`, `observe`, ...) on the
learner's tables, a `NamedTuple` of numpy arrays of the learner's own class. Each learner
module registers its implementation of a generic for its tables' class, and numba picks the
implementation by the tables' type when it compiles the kernel, into the kernel: no learner
is named in the kernel, and no branch on the learner runs per step. A tables class inherits
its parent's implementations (the class's method resolution order, as Python methods do),
so a learner that changes one piece (its target rule, say) subclasses its parent's tables
and registers that piece only. Each tables type compiles a kernel of its own (about 15-20 s
on this 2-core machine; numba's cache keeps it: `python -m trainers.fused` compiles them
all).

Examples:
    >>> from typing import NamedTuple
    >>> scale = generic("scale", "(tables, x) -> x times the tables' factor")
    >>> class Twice(NamedTuple):
    ...     factor: float
    >>> @scale.register(Twice)
    ... @piece
    ... def _twice(tables, x):
    ...     return tables.factor * x
    >>> @njit
    ... def call(tables, x):
    ...     return scale(tables, x)
    >>> call(Twice(2.0), 3.0)
    6.0
"""

from __future__ import annotations

import hashlib
import warnings
from pathlib import Path

import numpy as np
from numba import njit
from numba.core.errors import NumbaIRAssumptionWarning
from numba.extending import overload

from kshare_torch import rng

piece = njit(_nrt=False, inline="always")
"""The decorator of a learner's compiled pieces. A generic compiles its piece into the caller,
and numba inlines a piece that another calls directly: a call would pass every array of a
tables tuple as seven arguments each, and LLVM leaves such calls in place (measured: the
proposed method's tick 4x slower). Pieces never allocate, so they count no references
(which would cost a count per array read out of a tuple)."""

called_piece = njit(_nrt=False)
"""A piece that stays a call of its own, on the few arrays it reads: the larger ones (a
model's draw, a tick's update of the model), where inlining at every use would lengthen
the compile more than the call costs."""

# numba's inliner checks its own IR pedantically and warns about variables it renamed; the
# warnings say nothing about this code.
warnings.filterwarnings("ignore", category=NumbaIRAssumptionWarning)


def generic(name: str, doc: str, allocates: bool = False):
    """A compiled generic function; `doc` starts with its parameters, "(tables, a, b) -> ...".
    `.register(cls, ...)` adds a piece as its implementation for a tables class (and its
    subclasses, and the tables that name it as `PIECES_FROM`, that register none of their
    own; `lineage`).

    Outside compiled code it cannot be called (it has no Python implementation). Its
    dispatch costs nothing at run time: numba compiles the piece's code into the caller (a
    call would pass every array of the tables as separate arguments), with no reference
    counts unless it `allocates`, as a block's scratch does. Its parameters are written out
    (not *args), which numba's inliner needs.
    """
    params = doc[doc.index("(") + 1 : doc.index(")")]
    first = params.split(",")[0].strip()
    impls: dict[type, object] = {}

    def implementation(tables):
        cls = getattr(tables, "instance_class", None)
        for base in lineage(cls) if cls is not None else ():
            if base in impls:
                return impls[base].py_func  # the piece's code, compiled into the caller
        return None  # numba then reports "no implementation" for these types

    space: dict = {"implementation": implementation, "name": name}
    exec(  # a stub and a typing function with the generic's own parameters
        f"def {name}({params}):\n"
        f"    raise TypeError(name + ' is a compiled generic: call it from compiled code')\n"
        f"def typing({params}):\n"
        f"    return implementation({first})\n",
        space,
    )
    stub = space[name]
    stub.__doc__ = doc
    jit_options = {} if allocates else {"_nrt": False}
    overload(stub, jit_options=jit_options, inline="always", strict=False)(space["typing"])

    def register(*classes: type):
        def add(fn):
            for cls in classes:
                impls[cls] = fn
            return fn

        return add

    stub.register = register
    stub.implementations = impls
    return stub


def lineage(cls: type) -> list[type]:
    """The classes whose pieces a tables class takes, nearest first: its own class and
    parents, then those of the class it names as `PIECES_FROM` (a NamedTuple cannot extend
    another's fields: a learner's tables with more fields name the tables whose pieces they
    reuse), then the defaults registered for `tuple`."""
    own = [c for c in cls.__mro__ if c not in (tuple, object)]
    parent = getattr(cls, "PIECES_FROM", None)
    return own + (lineage(parent) if parent is not None else [tuple, object])


def numpy_view(t):
    """A numpy view of a contiguous CPU tensor's storage (no copy: the kernel writes the
    tensor in place)."""
    assert t.is_contiguous(), "the fused engine works in place on contiguous tensors"
    return t.numpy()


def stamp_with_sources(dispatcher, paths) -> None:
    """Make a cached kernel stale when any of the files `paths` changes, not only its own.

    numba checks a cached function against the source of its own file, but a kernel composed
    from pieces compiles their code into itself: after an edit to a learner module the cache
    would still hand out the old kernel. The cache's stamp becomes a hash of the kernel's
    own stamp and of every file whose pieces it may call (numba's private cache attributes:
    numba is pinned below 0.70).
    """
    cache = getattr(dispatcher, "_cache", None)
    cache_file = getattr(cache, "_cache_file", None)
    if cache_file is None:  # caching is off (NUMBA_DISABLE_JIT, no writable folder)
        return
    digest = hashlib.sha256(repr(cache_file._source_stamp).encode())
    for path in paths:
        digest.update(Path(path).read_bytes())
    cache_file._source_stamp = digest.hexdigest()


# --- the random streams, element by element (kshare_torch.rng) ------------------------------

mix32_one = njit(inline="always")(rng.mix32_int)
"""`rng.mix32` of one value (`rng.mix32_int`, compiled)."""


@njit(inline="always")
def tick_salt(tick):
    """`rng.tick_salt` compiled: the hash of tick `tick` that every row's draws mix in."""
    return mix32_one((tick * rng.TICK_SALT + 7) & rng.MASK)


@njit(inline="always")
def uniform(base, purpose_key):
    """One uniform of `Streams.uniforms_block`: row base `mix32(key ^ tick_salt)` and the
    purpose's key -> float32 in [0, 1) (24 bits)."""
    return np.float32(mix32_one(base ^ purpose_key) >> 8) * np.float32(1.0 / (1 << 24))


@njit(cache=True)
def uniforms_block(key, purpose_key, tick, n_ticks):
    """[n_ticks, N, P] float32: `Streams.uniforms_block` computed element by element (tested
    equal)."""
    out = np.empty((n_ticks, key.shape[0], purpose_key.shape[0]), dtype=np.float32)
    for t in range(n_ticks):
        salt = tick_salt(tick + t)
        for n in range(key.shape[0]):
            base = mix32_one(key[n] ^ salt)
            for p in range(purpose_key.shape[0]):
                out[t, n, p] = uniform(base, purpose_key[p])
    return out


@njit(inline="always")
def max4(q, i):
    """max(q[i], .., q[i + 3]), in the order torch's amax over 4 values gives (every order
    gives the same bits: max is exact)."""
    return max(max(q[i], q[i + 1]), max(q[i + 2], q[i + 3]))


def entry_for(dispatcher, *args):
    """The compiled entry of `dispatcher` for the types of `args` (compiled, or loaded from
    numba's cache, here): calling it skips numba's dispatch on the argument types, which for
    tuples of many arrays costs tens of microseconds a call, as much as a tick of a small
    batch. Every later call must pass arguments of the same types (the same tables)."""
    sig = tuple(dispatcher.typeof_pyval(a) for a in args)
    return dispatcher.compile(sig)
