"""Output paths checked before any work: none may replace an input, coincide with another or be unwritable,
and a plot path must name a format matplotlib writes (:mod:`nfvo.io.safety`, :mod:`nfvo.metrics.plots`)."""

from __future__ import annotations


def guard_outputs(outputs: dict, inputs, force: bool = False, *, plot: str | None = None,
                  folders: tuple[str, ...] = ()) -> None:
    """Raise NfvoError (one line) when an output would replace an input, two outputs are one file, a folder
    cannot be written, or ``plot`` has no format matplotlib writes."""
    from nfvo.io.safety import check_outputs

    check_outputs({**outputs, "plot": plot}, inputs, force, folders=folders)
    if plot is not None:
        from nfvo.metrics.plots import check_plot_path

        check_plot_path(plot)


def guard_sequence_outputs(seq, outputs: dict, force: bool = False, *, plot: str | None = None,
                           folders: tuple[str, ...] = ()) -> None:
    """:func:`guard_outputs` with the inputs of the :class:`~nfvo.io.sequences.Sequence` ``seq``."""
    from nfvo.io.safety import sequence_inputs

    guard_outputs(outputs, sequence_inputs(seq), force, plot=plot, folders=folders)
