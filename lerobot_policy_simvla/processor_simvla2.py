"""The `simvla2` processors: SimVLA's, found by LeRobot under the name it looks for
(`make_<type>_pre_post_processors` in the `processor_` module beside the config's)."""

from .processor_simvla import make_simvla_pre_post_processors as make_simvla2_pre_post_processors

__all__ = ["make_simvla2_pre_post_processors"]
