"""``python -m trainer bench``: collect benchmark figures from the suites and print them.

Each suite is a module with ``run(quick=False) -> list[dict]`` of ``{"name", "value", "unit"}``.
A suite whose module does not exist (yet) is skipped with a note on stderr.
"""

import importlib
import json
import sys

SUITES = ("bench.core", "bench.forest", "bench.mitsuba", "bench.memory", "bench.hd", "bench.loo",
          "bench.testsplit", "bench.rebuilds")


def _load(module_name):
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        # Only the suite itself (or its package) missing means "not written yet"; anything else is a bug.
        if err.name is not None and (module_name + ".").startswith(err.name + "."):
            return None
        raise


def collect(quick=False, suites=SUITES):
    """Figures of every available suite, in suite order."""
    figures = []
    for module_name in suites:
        module = _load(module_name)
        if module is None:
            print(f"note: bench suite {module_name} not available, skipped", file=sys.stderr)
            continue
        for figure in module.run(quick=quick):
            if set(figure) != {"name", "value", "unit"}:
                raise ValueError(f"{module_name}: a figure must have exactly name, value, unit: {figure}")
            figures.append(figure)
    return figures


def format_table(figures):
    width = max((len(f["name"]) for f in figures), default=4)
    return "\n".join(f"{f['name']:<{width}}  {f['value']:>14.6g}  {f['unit']}" for f in figures)


def main(json_lines=False, quick=False, suites=None):
    unknown = sorted(set(suites or ()) - set(SUITES))
    if unknown:
        raise SystemExit(f"error: unknown bench suite(s) {', '.join(unknown)}; known: {', '.join(SUITES)}")
    figures = collect(quick=quick, suites=suites or SUITES)
    if json_lines:
        for figure in figures:
            print(json.dumps(figure))
    else:
        print(format_table(figures))
