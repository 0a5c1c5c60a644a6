"""`o3d-geotr` command line: registration, reconstruction, data generation, evaluation."""
from __future__ import annotations

import click

from pipelines.evaluation.cli import evaluate
from pipelines.pairwise import register_command
from pipelines.reconstruction.cli import reconstruct_command
from pipelines.synthetic.cli import synth
from pipelines.training.cli import export_command, train_command


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
def main() -> None:
    """GeoTransformer point cloud registration for Open3D users."""


main.add_command(register_command)
main.add_command(reconstruct_command)
main.add_command(evaluate)
main.add_command(synth)
main.add_command(train_command)
main.add_command(export_command)

if __name__ == "__main__":
    main()
