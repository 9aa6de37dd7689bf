"""What the restricted unpicklers (`torch_load`, `numpy_pickle`) share: the errors a damaged
pickle raises, the memo check run before unpickling, Python 2 names, the harmless builtins both
allow, and the inert `Placeholder` a refused global becomes."""

from __future__ import annotations

import _compat_pickle
import collections
import pickle
import pickletools
import struct

from mwmjax.errors import damaged

# What the pickle machine raises on a damaged stream (a truncated opcode, an allowed callable
# given garbage arguments, a wrong container for BUILD/APPEND); readers turn these into MWMError.
PICKLE_ERRORS = (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError,
                 struct.error, OverflowError, MemoryError, RecursionError)


class Placeholder:
    """Stands in for a pickled object whose class `load_torch` does not rebuild.

    The class is never imported and nothing is called: the placeholder only records what the
    pickle said (`target` = "module.name", `args`, `kwargs`, `state`, `items`, `dictitems`), so
    e.g. an `argparse.Namespace` of training arguments reads back as `ph.state == {"lr": ...}`.
    """

    module = ""
    qualname = ""

    def __new__(cls, *args, **kwargs):
        obj = object.__new__(cls)
        obj.args, obj.kwargs, obj.state, obj.items, obj.dictitems = args, kwargs, None, [], {}
        return obj

    def __init__(self, *args, **kwargs):
        pass  # __new__ recorded the arguments; REDUCE calls both with the same ones

    @property
    def target(self) -> str:
        return f"{self.module}.{self.qualname}"

    def __setstate__(self, state):
        self.state = state

    def append(self, item):
        self.items.append(item)

    def extend(self, items):
        self.items.extend(items)

    def __setitem__(self, key, value):
        self.dictitems[key] = value

    def __repr__(self):
        return f"<Placeholder {self.target}>"


def placeholder_class(module: str, name: str) -> type:
    # One subclass per global so NEWOBJ (which needs a class) works; the name is only data.
    return type("Placeholder", (Placeholder,), {"module": str(module), "qualname": str(name)})



def as_str(x) -> str:
    return x.decode("ascii", "replace") if isinstance(x, bytes) else str(x)



def _codecs_encode(obj, encoding="utf-8", errors="strict"):
    # Protocol-2 pickles spell `bytes` as _codecs.encode(str, "latin1"); nothing else is honoured.
    if isinstance(obj, str) and as_str(encoding).lower().replace("_", "-") in ("latin1", "latin-1", "utf-8", "utf8", "ascii"):
        return obj.encode(as_str(encoding), "strict")
    return placeholder_class("_codecs", "encode")(obj, encoding, errors)


def py3_name(module: str, name: str) -> tuple[str, str]:
    """Python 2 spellings (protocol-2 pickles write `__builtin__`) as the default find_class maps them."""
    if (module, name) in _compat_pickle.NAME_MAPPING:
        return _compat_pickle.NAME_MAPPING[(module, name)]
    return _compat_pickle.IMPORT_MAPPING.get(module, module), name


SAFE_BUILTINS = {
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "complex"): complex,
    ("builtins", "bytearray"): bytearray,
    ("builtins", "slice"): slice,
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("_codecs", "encode"): _codecs_encode,
}



def check_memo_indices(f, label: str, what: str = "data.pkl") -> None:
    """Walk the opcodes of the pickle at f's position (f is left there) without running them.

    CPython's C unpickler sizes its memo table by the largest index a PUT names, so one damaged
    LONG_BINPUT can make it allocate and clear gigabytes. A pickler numbers its memo entries
    from 0 up, so an index beyond the count of opcodes read so far is damage."""
    start = f.tell()
    try:
        for n, (op, arg, _) in enumerate(pickletools.genops(f)):
            if op.name in ("PUT", "BINPUT", "LONG_BINPUT") and arg > n:
                raise damaged(label, f"its {what} pickle names memo entry {arg} after {n} opcodes; corrupt")
    except PICKLE_ERRORS as e:  # a truncated or unknown opcode: the unpickler would stop there too
        if any(w in str(e) for w in ("exhausted", "remain", "not enough data", "no newline")):  # pickletools' words
            raise damaged(label, f"truncated file: its {what} pickle ends early") from None
        raise damaged(label, f"corrupt {what} pickle: {type(e).__name__}: {str(e):.200}") from None
    finally:
        f.seek(start)

