"""A pickle reader that runs no code: only the globals a data file of numbers and words needs
(NumPy's array and scalar reconstruction, `collections.OrderedDict`) may be named, and any other
(`os.system`, `builtins.eval`, a class of the file's choosing) is refused before it is called.
The scripts that read the pickles users bring (GTA-Human annotations, text-to-motion's GloVe
index) load them through here, so that tpp never unpickles code, not even in its converters.
"""
import io
import pickle

# (module, name) pairs a pickle of plain data may name: NumPy arrays (both module spellings of
# NumPy 1.x and 2.x; `_frombuffer` for protocol 5), NumPy scalars and dtypes, ordered dicts, and
# `_codecs.encode`, with which protocol 2 spells bytes. Nothing here runs user code: they build
# arrays from bytes, parse a type string or encode a string.
ALLOWED = {
    ("_codecs", "encode"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("collections", "OrderedDict"),
}


class Refused(pickle.UnpicklingError):
    """The pickle names a global outside ALLOWED."""


class _Unpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if (module, name) in ALLOWED:
            return super().find_class(module, name)
        raise Refused(f"the pickle asks for {module}.{name}, which a data file does not need "
                      "(it may run code); refused, nothing of it was run")


def loads(data):
    """The object pickled in `data` (bytes), built from plain data only."""
    return _Unpickler(io.BytesIO(data)).load()


def load(path):
    """The object pickled in the file at `path`."""
    with open(path, "rb") as f:
        return _Unpickler(f).load()
