"""Every public function, class, method and property of ``jaxsusp`` and ``jaxsusp.synthesis`` has
a docstring (issue 18: "with shapes and units"; this test can only check that one is there).

Public means: no leading underscore, defined in the module being walked (re-exports are checked
where they are defined), and for members of a class: defined on that public class itself.
Modules whose own name starts with an underscore (``jaxsusp._checks``) are private and skipped;
``jaxsusp.experiments`` is an application, not the library, and is skipped too.
"""
import dataclasses
import importlib
import inspect
import pkgutil

import pytest

import jaxsusp
import jaxsusp.synthesis

# Modules whose offenders are being fixed in another change may be listed here (they then xfail,
# strict=False, and pass silently once fixed). Empty: every module is held to the rule. Never add
# a module here to make a new offender pass.
_PENDING_ELSEWHERE: frozenset[str] = frozenset()

_SKIPPED_PACKAGES = ("jaxsusp.experiments",)


def _module_names() -> list[str]:
    """Names of every public module of jaxsusp and jaxsusp.synthesis, sorted."""
    names = {"jaxsusp", "jaxsusp.synthesis"}
    for pkg in (jaxsusp, jaxsusp.synthesis):
        for info in pkgutil.walk_packages(pkg.__path__, prefix=pkg.__name__ + "."):
            name = info.name
            if any(part.startswith("_") for part in name.split(".")):
                continue
            if name.startswith(_SKIPPED_PACKAGES):
                continue
            names.add(name)
    return sorted(names)


def _has_own_doc(obj) -> bool:
    """True when ``obj`` carries a docstring written for it (not one generated or inherited)."""
    doc = obj.__doc__
    if not doc or not doc.strip():
        return False
    if inspect.isclass(obj):
        # dataclasses and NamedTuples fill a missing class docstring with their signature
        generated = obj.__name__ + "("
        if (dataclasses.is_dataclass(obj) or issubclass(obj, tuple)) and doc.startswith(generated):
            return False
    return True


def _unwrap_member(member):
    """The function object behind a class attribute (property getter, static/class method), or
    None when the attribute is not a callable member that needs a docstring."""
    if isinstance(member, (staticmethod, classmethod)):
        return member.__func__
    if isinstance(member, property):
        return member.fget
    if inspect.isfunction(member):
        return member
    return None


def _offenders(module) -> list[str]:
    """Qualified names of the public objects of ``module`` that lack a docstring."""
    missing = []
    if not _has_own_doc(module):
        missing.append(module.__name__)
    for name, obj in vars(module).items():
        if name.startswith("_"):
            continue
        if not (inspect.isfunction(obj) or inspect.isclass(obj)):
            continue
        if getattr(obj, "__module__", None) != module.__name__:
            continue  # imported from elsewhere: checked in its own module
        qual = f"{module.__name__}.{name}"
        if not _has_own_doc(obj):
            missing.append(qual)
        if inspect.isclass(obj):
            for attr, member in vars(obj).items():
                if attr.startswith("_"):
                    continue
                fn = _unwrap_member(member)
                if fn is None:
                    continue
                if getattr(fn, "__module__", module.__name__) != module.__name__:
                    continue  # e.g. a jax/numpy function stored on the class
                if not _has_own_doc(fn):
                    missing.append(f"{qual}.{attr}")
    return missing


def _params():
    out = []
    for name in _module_names():
        marks = []
        if name in _PENDING_ELSEWHERE:
            marks.append(pytest.mark.xfail(
                strict=False, reason="owned by another issue-18 helper; docstrings pending there"))
        out.append(pytest.param(name, marks=marks, id=name))
    return out


@pytest.mark.parametrize("module_name", _params())
def test_public_api_has_docstrings(module_name):
    module = importlib.import_module(module_name)
    missing = _offenders(module)
    assert not missing, (f"{len(missing)} public name(s) without a docstring in {module_name}:\n  "
                         + "\n  ".join(missing))


def test_walk_finds_the_library():
    names = _module_names()
    for expected in ("jaxsusp.tune", "jaxsusp.roads", "jaxsusp.synthesis.lmi",
                     "jaxsusp.synthesis.hinf_output_feedback"):
        assert expected in names
    assert not any(n.startswith("jaxsusp.experiments") for n in names)
