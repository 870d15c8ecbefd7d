"""Convert ROS 2 bags into a kuka_pouring dataset (conf/convert_bags.yaml):

    python -m diffpour.real_world.convert_bags input=DIR_OR_BAGS output=DATASET.zarr

The conversion itself is :func:`diffpour.real_world.bags.convert.convert_bags`. A mistake in
the config, the command line or the output dataset stops the run with one line naming it.
"""

import sys

import hydra
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import MissingMandatoryValue

from diffpour.real_world.bags.conversion_spec import ConversionSpec
from diffpour.real_world.bags.convert import convert_bags


@hydra.main(config_path="../../conf", config_name="convert_bags", version_base=None)
def main(cfg: DictConfig) -> None:
    try:
        spec = ConversionSpec.from_config(cfg)
        inputs = OmegaConf.to_container(cfg.input) if OmegaConf.is_list(cfg.input) else cfg.input
        summary = convert_bags(inputs, cfg.output, spec)
    except MissingMandatoryValue as err:
        _exit_with(f"{err.full_key}: missing; give {err.full_key}=PATH on the command line")
    except (ValueError, FileNotFoundError, FileExistsError) as err:
        # A mistake in the config, the command line or the output dataset (BagConfigError,
        # a store that is not a dataset): its message says what and where.
        _exit_with(str(err))
    print(summary.report())


def _exit_with(message: str) -> None:
    print(f"convert_bags: error: {message}", file=sys.stderr)
    sys.exit(2)


if __name__ == "__main__":
    main()
