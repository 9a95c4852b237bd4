"""Estimator options as text: ``KEY=VALUE`` (``run``/``score --option``) and ``ESTIMATOR:KEY=VALUE,...`` (pareto variants).

One parser for both (docs/cli.md, "Estimator options"; docs/pareto.md): a value that reads as an ``int``
is one, else a ``float``, else it stays a string. :func:`check_options` refuses a key the estimator does
not read and a value its constructor refuses, as one ``ValueError`` line naming the option (the CLI prints
it and exits 2, docs/cli.md "Errors").

Written by hand: the estimators read ``FilterConfig.options`` with ``dict.get`` and ignore keys they do not
know, so the keys each one reads are listed here (:data:`ESTIMATOR_OPTIONS`; tests/test_cli_options.py
checks the list against the estimators' sources). Values are checked by the estimators' own constructors.

Importing this module is cheap (no numpy): the commands' parsers read it.
"""

from __future__ import annotations

from typing import Any

from clients.experiments.plan import ESTIMATORS

__all__ = ["ESTIMATOR_OPTIONS", "option_value", "parse_option", "parse_variant", "options_from_args", "check_options"]

_SOFASTSLAM = ("backend", "h", "time_update")
_FASTSLAM = ("backend", "pose_jitter", "predict_noise")

#: The option keys each registered estimator reads (module docstrings of ``estimators/``; docs/pareto.md).
ESTIMATOR_OPTIONS: dict[str, tuple[str, ...]] = {
    "fastslam1": _FASTSLAM,
    "fastslam2": (*_FASTSLAM, "time_update"),
    "ufastslam": ("backend", "ut_alpha", "ut_alpha_landmark", "ut_beta", "ut_kappa"),
    "sofastslam": _SOFASTSLAM,
    "sofastslam-rm": (*_SOFASTSLAM, "lag", "mode"),
    "sofastslam-islands": (*_SOFASTSLAM, "islands"),
    "sofastslam-smooth": (*_SOFASTSLAM, "gap_s", "min_interval_s", "period_s", "max_iterations"),
}


def option_value(text: str) -> Any:
    """``"4"`` -> 4, ``"0.5"`` -> 0.5, anything else the string itself."""
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


def parse_option(text: str) -> tuple[str, Any]:
    """``"lag=4"`` -> ``("lag", 4)``; ``ValueError`` (naming ``text`` and the form) without a key or a value."""
    k, eq, v = text.partition("=")
    if not eq or not k or not v:
        raise ValueError(f"expected KEY=VALUE, got {text!r}")
    return k, option_value(v)


def parse_variant(spec: str) -> tuple[str, dict[str, Any]]:
    """``"sofastslam:remedy=resample-move,lag=4"`` -> ``("sofastslam", {"remedy": "resample-move", "lag": 4})``.

    A plain estimator name has no options; a registered name beyond the four (``sofastslam-rm``) is a
    variant with or without options. Raises ``ValueError`` naming the expected form."""
    name, _, opts = spec.partition(":")
    if name not in ESTIMATORS:
        from estimators.base import estimator_names  # the registry (numpy): only for a name not among the four

        if name not in estimator_names():
            raise ValueError(f"variant {spec!r}: expected ESTIMATOR[:KEY=VALUE,...] with ESTIMATOR one of "
                             f"{estimator_names()}")  # fmt: skip
    out: dict[str, Any] = {}
    for part in filter(None, opts.split(",")):
        try:
            k, v = parse_option(part)
        except ValueError:
            raise ValueError(f"variant {spec!r}: expected KEY=VALUE options separated by commas, got {part!r}") from None
        out[k] = v
    return name, out


def options_from_args(texts: list[str] | None) -> dict[str, Any]:
    """The options of repeated ``--option KEY=VALUE`` flags; a malformed or repeated one is a ``ValueError``."""
    out: dict[str, Any] = {}
    for text in texts or ():
        try:
            k, v = parse_option(text)
        except ValueError as exc:
            raise ValueError(f"--option {text}: {exc}") from None
        if k in out:
            raise ValueError(f"--option {text}: {k!r} given twice; expected each option once")
        out[k] = v
    return out


def _text(key: str, value: Any) -> str:
    return f"--option {key}={value}"


def check_options(estimator: str, options: dict[str, Any], particles: int) -> None:
    """Refuse options ``estimator`` would ignore or reject, as one line naming the option and what was expected.

    A key outside :data:`ESTIMATOR_OPTIONS` is unknown; each value is checked by constructing the estimator
    (unicycle placeholder model, ``particles`` particles: some bounds depend on M, e.g. ``islands <= M``)
    with that option alone, then with all of them, and the constructor's message is shown."""
    known = ESTIMATOR_OPTIONS.get(estimator)
    if known is None:  # a registered estimator not listed here: its options cannot be checked by key
        raise ValueError(f"estimator {estimator!r} takes no --option here; expected one of {sorted(ESTIMATOR_OPTIONS)}")
    for k, v in options.items():
        if k not in known:
            raise ValueError(f"{_text(k, v)}: unknown option of {estimator}; expected one of {list(known)}")
    if not options:
        return
    import numpy as np

    from estimators.base import FilterConfig, make_estimator

    def build(opts: dict[str, Any]) -> None:
        cfg = FilterConfig(motion_model="unicycle", motion_params={}, control_noise=np.array([0.1, 0.01]),
                           sigma_range_m=0.1, sigma_bearing_rad=0.01, particles=particles, options=dict(opts))  # fmt: skip
        make_estimator(estimator, cfg, np.random.default_rng(0))

    for k, v in options.items():
        try:
            build({k: v})
        except (ValueError, TypeError) as exc:
            raise ValueError(f"{_text(k, v)}: {exc}") from None
    try:
        build(options)
    except (ValueError, TypeError) as exc:
        given = " ".join(_text(k, v) for k, v in options.items())
        raise ValueError(f"{given}: {exc}") from None
