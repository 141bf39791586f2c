"""Parts of ``groundret paper``'s stages: the compact forms (``--compact``), the resolved settings
that key the retrieval and localization stages (so a changed default reruns what it changes), and
the localization call."""
from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Callable

# --compact: the families searched in their compact form, with the settings of the shipped default
# (assets/models/dml_cnn_compact_demo.json: plain PCA to 320 dims, 160 one-byte codes a vector)
DEFAULT_COMPACT = ("cnn",)
DEFAULT_COMPACT_DIMS = 320
DEFAULT_COMPACT_PQ = 160
DEFAULT_COMPACT_POWER = 0.0


def compact_families(conf: dict) -> list[str]:
    """The families searched in their compact form: --compact's, or by default those of
    DEFAULT_COMPACT that are trained."""
    given = conf.get("compact")
    families = list(conf.get("families") or [])
    return list(given) if given is not None else [f for f in DEFAULT_COMPACT if f in families]


def compact_conf(conf: dict, source: Path) -> dict:
    """``groundret project``'s conf for the compact form of the model ``source``."""
    return {"model": source, "dims": int(DEFAULT_COMPACT_DIMS if conf.get("compact_dims") is None else conf["compact_dims"]),
            "pq": int(DEFAULT_COMPACT_PQ if conf.get("compact_pq") is None else conf["compact_pq"]),
            "power": float(DEFAULT_COMPACT_POWER if conf.get("compact_power") is None else conf["compact_power"]),
            "textures": conf.get("textures")}


def project_model(pconf: dict, data: Path, target: Path, log: Callable[[str], None]) -> None:
    """``groundret project`` with ``pconf`` (``compact_conf``) into ``target``."""
    from groundret.training import projection

    projection.main(pconf, data, target, log=log)


def method_settings(method: str, options: dict) -> dict:
    """A retrieval's options with the method's defaults resolved (its stage key: a changed default reruns it)."""
    from groundret.retrieval.methods.registry import load_method
    from groundret.retrieval.retrieve import method_options

    return {n: str(v) for n, v in asdict(method_options(load_method(method), options)).items()}


def localize_settings(lconf: dict) -> dict:
    """The localization pipeline's settings, defaults resolved (its stage key, as ``method_settings``);
    against all references, without those of a top k's wider tries, which it never makes."""
    from groundret.localization.conf import TOP_K_ONLY, stage_conf

    settings = asdict(stage_conf({n: v for n, v in lconf.items() if v is not None}))
    return {n: v for n, v in settings.items() if not (lconf.get("mode") == "all" and n in TOP_K_ONLY)}


def run_localize(lconf: dict, data: Path, target: Path, retrievals: Path | None) -> None:
    """``groundret localize`` of one mode (``retrievals`` None: against all references) into ``target``."""
    from groundret.localization import localize

    localize.main({n: v for n, v in lconf.items() if v is not None}, data, target, retrievals)
