"""experiments/mutation.py's recheck helpers: reading a mutant's diff and applying it."""

import pytest

from experiments.mutation import apply_edit, mutant_edit

SHOW = """# mwmjax.diffusion.x__nonzero__mutmut_1: survived
--- mwmjax/diffusion.py
+++ mwmjax/diffusion.py
@@ -1,3 +1,3 @@
 def _nonzero(i, x):
-    return (i > 0).astype(x.dtype)
+    return (i > 0).astype(None)
"""


def test_mutant_edit_reads_the_changed_line():
    assert mutant_edit(SHOW) == ("    return (i > 0).astype(x.dtype)", "    return (i > 0).astype(None)")
    deleted = SHOW.replace("+    return (i > 0).astype(None)\n", "")
    assert mutant_edit(deleted) == ("    return (i > 0).astype(x.dtype)", "")
    with pytest.raises(ValueError, match="not a one-line mutant"):
        mutant_edit(SHOW + "-    y = 1\n")


def test_apply_edit_replaces_exactly_one_whole_line():
    src = "a = 1\n    return (i > 0).astype(x.dtype)\nb = 2\n"
    assert apply_edit(src, "    return (i > 0).astype(x.dtype)", "    return 0") == "a = 1\n    return 0\nb = 2\n"
    with pytest.raises(ValueError, match="occurs 0 times"):
        apply_edit(src, "return (i > 0).astype(x.dtype)", "x")  # a part of a line is not the line
    with pytest.raises(ValueError, match="occurs 2 times"):
        apply_edit(src + "a = 1\n", "a = 1", "a = 2")


def test_apply_edit_indents_a_methods_mutant_as_the_file_has_it():
    """mutmut show prints a method's body dedented by one level: the edit matches it at the file's indentation."""
    src = "class A:\n    def f(self):\n        return 1\n"
    assert apply_edit(src, "    return 1", "    return 2", "    ") == "class A:\n    def f(self):\n        return 2\n"
    with pytest.raises(ValueError, match="0 times"):
        apply_edit(src, "    return 1", "    return 2")  # without the indent the dedented line is not in the file
