"""Job parameters: their kinds, limits and validation when a job is submitted.

Every path parameter is confined to the work directory (``confined_path``: symlinks resolved) and
stored relative to it; an output may not be, or lie inside, an input; the service's own files
(its job table and lock) are never outputs.  ``JobType`` binds a job's name, parameters, function
and cross-parameter check (``trainer.service.job_types``).
"""

import dataclasses
import os
import pathlib
import re

from addon.core.atomic import AliasError, check_outputs
from addon.core.paths import class_count

TABLE_NAME = "jobs"          # the folder of job files inside the work directory
LOCK_NAME = "service.lock"   # held by the one service of the work directory (trainer/service/server.py)

REQUIRED = object()

# Limits checked when a job is submitted, before anything is allocated (docs/service.md, "Limits").
MAX_TIME_S = 24 * 3600.0          # one render budget; a longer one is a typo, not a plan
MAX_SAMPLES = 1 << 20             # one fixed-work render (samples per pixel or SPPM iterations)
SEED_LIMIT = 2 ** 31              # seeds are written as 32-bit EXR ints; every derived seed stays below
MAX_DATASET_RENDERS = 1000        # budgets x runs of one dataset job (x 1 scene): 2000 renders + reference
MAX_FEATURE_NAMES = class_count() # one column per Heckbert class up to path length 10 is already 2047


class ParamError(ValueError):
    """A job parameter that is missing, of the wrong type, or a path leaving the work directory."""

    def __init__(self, name, message):
        super().__init__(f"parameter {name!r}: {message}")
        self.name = name


def confined_path(workdir, value, name):
    """``value`` (relative to ``workdir``, or absolute) resolved with symlinks; it must stay inside."""
    if not isinstance(value, str) or not value.strip():
        raise ParamError(name, f"must be a non-empty path string, got {value!r}")
    if "\0" in value:
        raise ParamError(name, "contains a NUL byte")
    workdir = pathlib.Path(workdir)
    resolved = pathlib.Path(os.path.realpath(workdir / value))
    if resolved != workdir and workdir not in resolved.parents:
        raise ParamError(name, f"{value!r} resolves to {resolved}, outside the work directory {workdir}")
    return resolved


@dataclasses.dataclass(frozen=True)
class Param:
    """One job parameter.  ``kind``: file / dir / files (must exist in the work directory), out (a
    file the job writes, staged), outdir (a directory the job fills), name (a plain file name), strs,
    choice, choices, int, number, numbers (non-empty lists where plural)."""

    name: str
    kind: str
    help: str
    default: object = REQUIRED
    choices: tuple = ()
    minimum: float = None
    suffix: str = ""
    maximum: float = None        # the largest value of a number
    max_items: int = None        # the most items of a list

    def check(self, value, workdir):
        """The JSON value to store for this parameter, or ``ParamError``."""
        if value is None:
            if self.default is REQUIRED:
                raise ParamError(self.name, "is required")
            return self.default
        checker = getattr(self, f"_check_{self.kind}")
        try:
            return checker(value, workdir)
        except OSError as err:  # a path the file system refuses to look at (too long, no permission)
            raise ParamError(self.name, f"cannot be used: {err.strerror or err}") from None

    def _check_file(self, value, workdir):
        path = confined_path(workdir, value, self.name)
        if not path.is_file():
            raise ParamError(self.name, f"no file {value!r} in the work directory")
        return relative(path, workdir)

    def _check_dir(self, value, workdir):
        path = confined_path(workdir, value, self.name)
        if not path.is_dir():
            raise ParamError(self.name, f"no directory {value!r} in the work directory")
        return relative(path, workdir)

    def _check_package(self, value, workdir):
        """A scene package that loads (resolution, meshes, numbers): refused now, not mid-render."""
        from addon.core.scene_package import ScenePackageError, load_package
        relative = self._check_dir(value, workdir)
        try:
            load_package(confined_path(workdir, relative, self.name))
        except ScenePackageError as err:
            raise ParamError(self.name, str(err)) from None
        return relative

    def _check_out(self, value, workdir):
        path = confined_path(workdir, value, self.name)
        if self.suffix and path.suffix.lower() != self.suffix:
            raise ParamError(self.name, f"{value!r} must end in {self.suffix}")
        if path.is_dir() or _reserved(path, workdir):
            raise ParamError(self.name, f"{value!r} is a directory or the service's own file, not an output file")
        return relative(path, workdir)

    def _check_outdir(self, value, workdir):
        path = confined_path(workdir, value, self.name)
        if (path.exists() and not path.is_dir()) or _reserved(path, workdir):
            raise ParamError(self.name, f"{value!r} exists and is not a directory, or is the service's own")
        return relative(path, workdir)

    def _check_files(self, value, workdir):
        if not isinstance(value, list) or not value:
            raise ParamError(self.name, f"must be a non-empty list of paths, got {_short(value)}")
        return [self._check_file(item, workdir) for item in self._counted(value)]

    def _check_name(self, value, workdir):
        if not isinstance(value, str) or not re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.-]*", value):
            raise ParamError(self.name, f"must be a plain name (letters, digits, '_', '-', '.'), got {value!r}")
        return value

    def _check_strs(self, value, workdir):
        if not isinstance(value, list) or not all(isinstance(item, str) and item for item in value):
            raise ParamError(self.name, f"must be a list of non-empty strings, got {_short(value)}")
        if len(set(value)) != len(value):
            raise ParamError(self.name, "names a column twice")
        return self._counted(value)

    def _check_choice(self, value, workdir):
        if value not in self.choices:
            raise ParamError(self.name, f"must be one of {', '.join(map(repr, self.choices))}, got {value!r}")
        return value

    def _check_int(self, value, workdir):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParamError(self.name, f"must be an integer, got {value!r}")
        return self._bounded(value)

    def _check_number(self, value, workdir):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value != value \
                or value in (float("inf"), float("-inf")):
            raise ParamError(self.name, f"must be a finite number, got {value!r}")
        return self._bounded(float(value))

    def _check_numbers(self, value, workdir):
        if not isinstance(value, list) or not value:
            raise ParamError(self.name, f"must be a non-empty list of numbers, got {_short(value)}")
        return [self._check_number(item, workdir) for item in self._counted(value)]

    def _check_choices(self, value, workdir):
        if not isinstance(value, list) or not value:
            raise ParamError(self.name, f"must be a non-empty list, got {value!r}")
        return [self._check_choice(item, workdir) for item in value]

    def _bounded(self, value):
        if self.minimum is not None and value < self.minimum:
            raise ParamError(self.name, f"must be >= {self.minimum}, got {value!r}")
        if self.maximum is not None and value > self.maximum:
            raise ParamError(self.name, f"must be <= {self.maximum:g}, got {value!r}")
        return value

    def _counted(self, items):
        """A list parameter within its item limit, checked before its items are."""
        if self.max_items is not None and len(items) > self.max_items:
            raise ParamError(self.name, f"has {len(items)} items, more than the limit of {self.max_items}")
        return items

    def resolve(self, value, ctx):
        """The value the job's function receives: paths made absolute again (and outputs staged)."""
        if self.kind in ("file", "dir", "package", "outdir") and value is not None:
            return confined_path(ctx.workdir, value, self.name)
        if self.kind == "files" and value is not None:
            return [confined_path(ctx.workdir, item, self.name) for item in value]
        if self.kind == "out" and value is not None:
            return ctx.stage(confined_path(ctx.workdir, value, self.name))
        return value


@dataclasses.dataclass(frozen=True)
class JobType:
    """A job type: its parameters and ``function(ctx, **params) -> dict`` of extra result fields."""

    name: str
    help: str
    params: tuple
    function: object
    check: object = None    # check(params, workdir) -> None, raises ParamError: rules across parameters

    def validate(self, params, workdir):
        known = {param.name for param in self.params}
        unknown = sorted(set(params) - known)
        if unknown:
            raise ParamError(unknown[0], f"unknown; {self.name} jobs take {', '.join(sorted(known))}")
        checked = {param.name: param.check(params.get(param.name), workdir) for param in self.params}
        if self.check is not None:
            self.check(checked, pathlib.Path(workdir))
        return checked

    def run(self, ctx, **params):
        resolved = {param.name: param.resolve(params[param.name], ctx) for param in self.params}
        result = {param.name: params[param.name] for param in self.params
                  if param.kind in ("out", "outdir") and params[param.name] is not None}
        result.update(self.function(ctx, **resolved) or {})
        return result

    def describe(self):
        return {"help": self.help,
                "params": {param.name: {"kind": param.kind, "help": param.help,
                                        "required": param.default is REQUIRED,
                                        **({"default": param.default}
                                           if param.default not in (REQUIRED, None) else {}),
                                        **({"choices": list(param.choices)} if param.choices else {})}
                           for param in self.params}}


def relative(path, workdir):
    return str(pathlib.Path(path).relative_to(workdir)) if pathlib.Path(path) != pathlib.Path(workdir) else "."



def check_apart(params, workdir, inputs, outputs):
    """No output may be, or lie inside, an input (checked by resolved path and inode at submit)."""
    try:
        check_outputs({name: workdir / params[name] for name in inputs},
                      {name: workdir / params[name] for name in outputs})
    except AliasError as err:
        raise ParamError(err.output, str(err)) from None


def seed_param(meaning):
    return Param("seed", "int", meaning, 0, minimum=0, maximum=SEED_LIMIT - 1)


def seconds(name, meaning, kind="number", max_items=None, default=REQUIRED):
    return Param(name, kind, meaning, default, minimum=0.01, maximum=MAX_TIME_S, max_items=max_items)


def _reserved(path, workdir):
    """Whether ``path`` is the service's own: the job table folder or something in it, the lock file."""
    workdir = pathlib.Path(workdir)
    return path in (workdir / TABLE_NAME, workdir / LOCK_NAME) or workdir / TABLE_NAME in path.parents


def _short(value, limit=80):
    """``repr(value)`` cut to ``limit`` characters: an error message must not echo a megabyte."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


