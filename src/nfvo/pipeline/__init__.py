"""The pipeline: one frame pair at a time (``frontend``), a multi-frame window over the pairs (``backend``), and
the stream that runs them over a sequence and hands out final poses (``stream``); ``track`` writes the stream
to a trajectory file.

Where things live: how one pair's motion is found (starts, the layer, the trust region, the refinement, the
degenerate-pair policy) is :mod:`nfvo.pipeline.frontend`; how step lengths and poses are made consistent over
several frames is :mod:`nfvo.pipeline.backend`; prefetching, resume state and output lag are
:mod:`nfvo.pipeline.stream`; files, locks and the run's summary are :mod:`nfvo.pipeline.track`.
"""
