"""`o3d-geotr` command line: registration, reconstruction, data generation, evaluation."""
from __future__ import annotations

import click


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
def main() -> None:
    """GeoTransformer point cloud registration for Open3D users."""


if __name__ == "__main__":
    main()
