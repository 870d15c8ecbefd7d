"""Config values as plain Python containers."""

from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf


def to_plain(obj: Any) -> Any:
    """OmegaConf containers -> resolved dicts/lists; anything else unchanged.

    Components take their arguments from Hydra as DictConfig/ListConfig or from Python as
    plain values; converting once at their boundary lets them treat both alike.
    """
    if isinstance(obj, (DictConfig, ListConfig)):
        return OmegaConf.to_container(obj, resolve=True)
    return obj
