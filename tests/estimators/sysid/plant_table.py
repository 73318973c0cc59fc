"""The measured table of docs/identify.md's sections on the canonical and the lag plants.

The scenes of test_identify_plants.py over more seeds: the paper's mirror (canonical n = 2, the
second-order fit beside it) and the mirror behind a 50 /s lag (``lag=True`` and canonical
n = 3), each nominal off by the tests' offset sets, each set on recordings of its own seeds
(``--seeds`` of them: set i seeds i S .. (i + 1) S - 1). Per scene and parametrization: the largest
|z| of the parameters (and of the derived figures) against the truth, the IBE's output error
on the identified model over its error on the true model, the same ratio for its worst state
(each state's RMS error in the recording's coordinates: a canonical fit keeps the output's
meaning, not every state's), ``chi2/dof`` and the seconds of the fit. Run from the repository root::

    python tests/estimators/sysid/plant_table.py --seeds 3
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
import warnings

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from sysid_worlds import lag_recording, mirror, off_recording, output_and_state_errors  # noqa: E402
from test_identify_plants import LAG_SETS, OFFSETS, _kernel_truth, _prefixed, _z  # noqa: E402

from estimators import IBE, identify  # noqa: E402
from estimators.sysid import IdentificationWarning  # noqa: E402
from estimators.sysid.model import CanonicalModel, LagModel  # noqa: E402


def _label(offsets: dict) -> str:
    short = {"natural_frequency": "w", "damping": "z", "brightness": "f", "width": "s", "gain": "g", "rate": "p"}
    return " ".join(f"{short[k]}{100 * (v - 1):+.0f}%" for k, v in offsets.items() if v != 1.0)


def _row(name: str, offsets: dict, fits: list) -> str:
    z = [max(abs(v) for k, v in f["z"].items() if k in f["params"]) for f in fits]
    zd = [max((abs(v) for k, v in f["z"].items() if k not in f["params"]), default=float("nan")) for f in fits]
    ratio = [f["ratio"] for f in fits]
    state = [f["state"] for f in fits]
    chi2 = [f["chi2"] for f in fits]
    derived = f"{max(zd):.2f}" if zd and zd[0] == zd[0] else "-"
    return (f"| {name} | {_label(offsets)} | {len(fits)} | {max(z):.2f} | {derived} | "
            f"{min(ratio):.2f}-{max(ratio):.2f} | {min(state):.3g}-{max(state):.3g} | "
            f"{min(chi2):.3f}-{max(chi2):.3f} | "
            f"{statistics.median(f['seconds'] for f in fits):.1f} |")


def _fit(rec, nominal, e_true: tuple, truth: dict, **options) -> dict:
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("error", IdentificationWarning)
        ident = identify(nominal, **options)
    seconds = time.perf_counter() - t0
    output, states = output_and_state_errors(rec, IBE(**ident.model_kwargs()))
    return {"z": _z(ident, {k: v for k, v in truth.items() if k in ident.names or k in ident.derived_names}),
            "params": set(ident.names), "ratio": output / e_true[0], "state": float(max(states / e_true[1])),
            "chi2": ident.chi2_dof, "seconds": seconds}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3, help="seeds per offset set (default 3)")
    args = parser.parse_args(argv)
    print("| fit | nominal off | seeds | max abs z (parameters) | max abs z (derived) | IBE error / true-model "
          "error | worst state's error / true-model's | chi2/dof | s per fit |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    physical = {"axis0.natural_frequency": 20.0, "axis0.damping": 0.015, "axis0.gain": 2.25}
    for i, offsets in enumerate(OFFSETS):  # each offset set on recordings of its own seeds
        fits = {"second_order": [], "canonical": []}
        for seed in range(i * args.seeds, (i + 1) * args.seeds):
            rec, nominal, truth = off_recording(seed, offsets)
            e_true = output_and_state_errors(rec, IBE(**rec.model_kwargs()))
            fits["second_order"].append(_fit(rec, nominal, e_true, truth))
            can = CanonicalModel.from_plant(mirror())
            fits["canonical"].append(_fit(rec, nominal, e_true, _prefixed(can.names, can.theta0) | physical
                                          | _kernel_truth(offsets), plant="canonical"))
        print(_row("mirror, second order", offsets, fits["second_order"]))
        print(_row("mirror, canonical n = 2", offsets, fits["canonical"]))
    for i, offsets in enumerate(LAG_SETS):
        fits = {"lag": [], "canonical": []}
        for seed in range(i * args.seeds, (i + 1) * args.seeds):
            rec, nominal, plant = lag_recording(seed, offsets)
            lag, can = LagModel.from_plant(plant), CanonicalModel.from_plant(plant)
            e_true = output_and_state_errors(rec, IBE(**rec.model_kwargs()))
            fits["lag"].append(_fit(rec, nominal, e_true, _prefixed(lag.names, lag.theta0)
                                    | _kernel_truth(offsets), lag=True))
            fits["canonical"].append(_fit(rec, nominal, e_true, _prefixed(can.names, can.theta0) | physical
                                          | {"axis0.rate": 50.0} | _kernel_truth(offsets), plant="canonical"))
        print(_row("mirror behind a lag, lag=True", offsets, fits["lag"]))
        print(_row("mirror behind a lag, canonical n = 3", offsets, fits["canonical"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
