"""The trace port and the writer name every call the runner makes, with ``TraceDB``'s own parameters."""

import inspect

from cell.trace.db import TraceDB
from cell.trace.port import TracePort
from cell.trace.writer import TraceWriter


def _calls(cls) -> dict[str, inspect.Signature]:
    """The public calls of ``cls`` and of the classes it is composed of (TraceDB: its jobs' mixins)."""
    found: dict[str, inspect.Signature] = {}
    for base in reversed(cls.__mro__):
        if base is object or base.__module__ == "typing":
            continue
        found |= {
            n: inspect.signature(v) for n, v in vars(base).items() if not n.startswith("_") and callable(v)
        }
    return found


def test_the_writer_implements_every_call_of_the_port_with_its_signature():
    writer = _calls(TraceWriter)
    for name, sig in _calls(TracePort).items():
        assert name in writer, name
        assert list(writer[name].parameters.values()) == list(sig.parameters.values()), name


def test_every_call_the_writer_forwards_has_the_stores_parameters_and_nothing_is_forwarded_by_name():
    assert "__getattr__" not in vars(TraceWriter)
    store = _calls(TraceDB)
    forwarded = {
        n: s for n, s in _calls(TraceWriter).items() if n in store and n not in ("close", "transaction")
    }
    assert len(forwarded) >= 20
    for name, sig in forwarded.items():
        assert list(sig.parameters.values()) == list(store[name].parameters.values()), name
        # a queued write answers None at once; a read or a value-returning write answers the store's type
        expected = "None" if name in TraceWriter.DEFERRED else store[name].return_annotation
        assert sig.return_annotation == expected, name
