"""The measurement report: table, ISO 14253-1 decisions, JSON, CSV and a deviation plot.

One row per characteristic: nominal, measured value, deviation, the task-specific
expanded uncertainty ``U`` (k = 2, :mod:`cmm_ros.core.measure.taskmc`), the tolerance
and the decision of ISO 14253-1 (:func:`cmm_ros.core.uncertainty.decision.decide`, the
project's one decision rule):

* a two-sided tolerance ``[lo, hi]`` on the deviation is judged as
  ``|deviation - (lo + hi) / 2|`` against the half-width ``(hi - lo) / 2``: *conforms*
  when ``lo + U <= deviation <= hi - U``, *does not conform* when the deviation lies
  more than ``U`` outside ``[lo, hi]``, *undecided* otherwise;
* a form tolerance ``[0, t]`` judges the form value against ``t`` with its one-sided
  ``U`` (conservative: the conformance zone is ``value <= t - U``).

JSON (SI: m, rad): ``{"characteristics": [{"name", "kind", "value", "nominal",
"deviation", "u", "U", "k", "unit", "decision", "tolerance", "interval", ...}],
"program", "workpiece", "machine", "uncertainty", "not_found"}``.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..uncertainty.decision import FAIL, PASS, decide
from .evaluation import CharacteristicResult
from .taskmc import CharacteristicUncertainty, coverage_interval

__all__ = ['CONFORMS', 'DOES_NOT_CONFORM', 'UNDECIDED', 'NO_TOLERANCE', 'ReportRow',
           'MeasurementReport', 'build_report', 'decision', 'plot_deviations']

CONFORMS, DOES_NOT_CONFORM, UNDECIDED, NO_TOLERANCE = (
    'conforms', 'does not conform', 'undecided', 'no tolerance')


def decision(result: CharacteristicResult, unc: CharacteristicUncertainty | None) -> str:
    """ISO 14253-1 decision of one characteristic (see the module docstring).

    ``'no tolerance'`` without a tolerance; ``'undecided'`` when the value or its U is
    not known (a refused feature, no uncertainty evaluated).
    """
    if result.tolerance is None:
        return NO_TOLERANCE
    big_u = math.nan if unc is None else unc.U
    if not (math.isfinite(result.value) and math.isfinite(big_u)):
        return UNDECIDED
    lo, hi = result.tolerance
    if unc is not None and unc.one_sided:
        err, mpe = max(result.value, 0.0), hi
    else:
        err, mpe = abs(result.deviation - 0.5 * (lo + hi)), 0.5 * (hi - lo)
    d = str(decide(err, mpe, big_u)[()])
    return CONFORMS if d == PASS else DOES_NOT_CONFORM if d == FAIL else UNDECIDED


@dataclass(frozen=True)
class ReportRow:
    """One characteristic with its uncertainty and decision (SI)."""

    result: CharacteristicResult
    uncertainty: CharacteristicUncertainty | None
    decision: str

    @property
    def interval(self) -> tuple[float, float]:
        """95 % interval of the measurand (NaN without uncertainty)."""
        if self.uncertainty is None or not math.isfinite(self.result.value):
            return (math.nan, math.nan)
        return coverage_interval(self.result.value, self.uncertainty)

    def summary(self) -> dict[str, Any]:
        r, u = self.result, self.uncertainty
        out: dict[str, Any] = {
            'name': r.name, 'kind': r.kind, 'value': r.value, 'nominal': r.nominal,
            'deviation': r.deviation, 'u': math.nan if u is None else u.u,
            'U': math.nan if u is None else u.U, 'k': 2.0, 'unit': r.unit,
            'decision': self.decision,
            'tolerance': None if r.tolerance is None else list(r.tolerance),
            'interval': list(self.interval), 'features': list(r.features), 'note': r.note}
        if u is not None:
            out.update({'bias': u.bias, 'u_first_order': u.u_first_order,
                        'one_sided': u.one_sided, 'error_interval': list(u.interval)})
        return out


@dataclass(frozen=True)
class MeasurementReport:
    """Rows plus what was measured with what.

    Attributes
    ----------
    rows : list of ReportRow
    info : dict
        ``program``, ``workpiece``, ``machine`` (seed, configuration), ``uncertainty``
        (population, machines), ``not_found`` ... (JSON-ready).
    """

    rows: list[ReportRow]
    info: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {'characteristics': [r.summary() for r in self.rows], **self.info}

    def table(self) -> str:
        """Human table: lengths in mm (values) and um (deviations, U), angles in urad."""
        head = ('characteristic', 'kind', 'nominal', 'measured', 'deviation', 'U (k=2)',
                'tolerance', 'decision')
        rows = []
        for row in self.rows:
            r, u = row.result, row.uncertainty
            vs, ds, vu, du = (1e3, 1e6, 'mm', 'um') if r.unit == 'm' else (1e6, 1e6, 'urad',
                                                                          'urad')
            tol = '' if r.tolerance is None else \
                f'[{r.tolerance[0] * ds:+.3f}, {r.tolerance[1] * ds:+.3f}] {du}'
            big_u = '' if u is None else f'{u.U * ds:.4f} {du}' + \
                (' (one-sided)' if u.one_sided else '')
            rows.append((r.name, r.kind, _num(r.nominal * vs, 6) + f' {vu}',
                         _num(r.value * vs, 6) + f' {vu}', _num(r.deviation * ds, 4) + f' {du}',
                         big_u, tol, row.decision))
        widths = [max(len(str(x[i])) for x in [head, *rows]) for i in range(len(head))]
        lines = ['  '.join(str(c).ljust(w) for c, w in zip(head, widths, strict=True))]
        lines.append('  '.join('-' * w for w in widths))
        lines += ['  '.join(str(c).ljust(w) for c, w in zip(x, widths, strict=True))
                  for x in rows]
        notes = [f'{row.result.name}: {row.result.note}' for row in self.rows if row.result.note]
        return '\n'.join(lines + notes)

    def to_csv(self) -> str:
        """CSV, SI units (m, rad), one row per characteristic."""
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator='\n')
        w.writerow(['name', 'kind', 'unit', 'nominal', 'value', 'deviation', 'u', 'U', 'k',
                    'tolerance_lower', 'tolerance_upper', 'interval_lower', 'interval_upper',
                    'decision', 'note'])
        for row in self.rows:
            d = row.summary()
            tol = d['tolerance'] or ['', '']
            w.writerow([d['name'], d['kind'], d['unit'], _csv(d['nominal']), _csv(d['value']),
                        _csv(d['deviation']), _csv(d['u']), _csv(d['U']), d['k'],
                        _csv(tol[0]), _csv(tol[1]), _csv(d['interval'][0]),
                        _csv(d['interval'][1]), d['decision'], d['note']])
        return buf.getvalue()


def _num(v: float, digits: int) -> str:
    return 'n/a' if not math.isfinite(v) else f'{v:.{digits}f}'


def _csv(v: Any) -> str:
    if v is None or v == '':
        return ''
    f = float(v)
    return repr(f) if math.isfinite(f) else ''


def build_report(results: Sequence[CharacteristicResult],
                 uncertainty: Mapping[str, CharacteristicUncertainty] | None = None,
                 info: Mapping[str, Any] | None = None) -> MeasurementReport:
    """Join results with their uncertainty (by name) and decide each."""
    unc = dict(uncertainty or {})
    rows = [ReportRow(r, unc.get(r.name), decision(r, unc.get(r.name))) for r in results]
    return MeasurementReport(rows, dict(info or {}))


def plot_deviations(report: MeasurementReport, path: str | Path, title: str = '') -> Path:
    """Deviation of every characteristic with its U bar and tolerance (um / urad).

    Lengths and angles share the axis in micro-units (um, urad; the label says which).
    """
    import matplotlib
    matplotlib.use('Agg', force=True)
    import matplotlib.pyplot as plt
    rows = report.rows
    n = len(rows)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.8 * n + 2.0), 4.5))
    x = np.arange(n)
    dev = np.array([r.result.deviation if r.result.kind not in _FORMS else r.result.value
                    for r in rows]) * 1e6
    big_u = np.array([math.nan if r.uncertainty is None else r.uncertainty.U for r in rows]) * 1e6
    colours = {CONFORMS: 'tab:green', DOES_NOT_CONFORM: 'tab:red', UNDECIDED: 'tab:orange',
               NO_TOLERANCE: 'tab:blue'}
    for i, r in enumerate(rows):
        c = colours.get(r.decision, 'tab:blue')
        if r.uncertainty is not None and r.uncertainty.one_sided:
            ax.errorbar([i], [dev[i]], yerr=[[big_u[i]], [0.0]], fmt='s', color=c, capsize=4)
        else:
            ax.errorbar([i], [dev[i]], yerr=[big_u[i]] if np.isfinite(big_u[i]) else None,
                        fmt='o', color=c, capsize=4)
        if r.result.tolerance is not None:
            lo, hi = (v * 1e6 for v in r.result.tolerance)
            ax.hlines([lo, hi], i - 0.3, i + 0.3, colors='k', linestyles='--', linewidth=1)
    ax.axhline(0.0, color='grey', linewidth=0.8)
    ax.set_xticks(x)
    ax.set_xticklabels([f'{r.result.name}\n({"urad" if r.result.unit == "rad" else "um"})'
                        for r in rows], rotation=30, ha='right', fontsize=8)
    ax.set_ylabel('deviation (form: value), um or urad')
    ax.set_title(title or 'deviations from nominal with U (k = 2); dashed: tolerance')
    ax.grid(alpha=0.3)
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


_FORMS = ('form', 'flatness', 'sphericity', 'cylindricity', 'roundness', 'straightness')
