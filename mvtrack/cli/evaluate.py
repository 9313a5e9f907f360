"""``mvtrack evaluate POSES TRUTH --body BODY``: 3D accuracy of a tracking result."""

from __future__ import annotations

import csv
import io
import json
import logging

import click

from . import command

log = logging.getLogger(__name__)


@command("evaluate")
@click.argument("poses", metavar="POSES")
@click.argument("truth", metavar="TRUTH")
@click.option("--body", "body_path", required=True, type=click.Path(dir_okay=False),
              help="Body model (body.yaml) of both pose files.")
@click.option("--threshold", type=float, default=0.1, show_default=True,
              help="A frame is lost when its mean joint error exceeds this (m).")
@click.option("--csv", "csv_path", help="Write per-frame errors as CSV to this file.")
@click.option("--plot", "plot_path", help="Write a PNG plot of the error against the frame.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON instead of a table.")
def evaluate_cmd(poses, truth, body_path, threshold, csv_path, plot_path, as_json):
    """Compare tracked POSES with ground-truth TRUTH (both pose .jsonl; - for stdin).

    Prints the mean and max 3D error (mm) of the joint centres and the distal
    markers (hands, feet, head top, ...), per-part rotation errors (deg; split
    into the swing of the part's z axis, the bone's direction, and the twist
    about it), and the number of frames until the first loss (mean joint error
    above --threshold).
    """
    from ..body import load_body
    from ..evaluate import evaluate, format_table, plot
    from ..fileio import atomic_write_text
    from ..posefile import PoseReader

    if not threshold > 0:
        raise click.BadParameter(f"expected a positive distance (m), got {threshold}", param_hint="--threshold")
    if poses == "-" and truth == "-":
        raise click.UsageError("only one of POSES and TRUTH can be read from stdin")
    body = load_body(body_path)
    est_reader, truth_reader = PoseReader(poses), PoseReader(truth)
    ev = evaluate(body, list(est_reader), list(truth_reader), threshold,
                  source_est=est_reader.source, source_truth=truth_reader.source)
    if csv_path:
        rows = ev.rows()
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=list(rows[0].keys()), lineterminator="\n")
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.3f}" if isinstance(v, float) else v) for k, v in r.items()})
        atomic_write_text(csv_path, buf.getvalue())
    if plot_path:
        plot(ev, plot_path)
    if as_json:
        click.echo(json.dumps(ev.summary(), indent=1, allow_nan=True))
    else:
        click.echo(format_table(ev))
