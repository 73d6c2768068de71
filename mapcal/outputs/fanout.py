"""One object for the protocol's side channels: the rerun recorder (mapcal.outputs.recording) and the OpenIGTLink
stream (mapcal.outputs.igtl) both take the protocol's edge calls (``log_midplane_sample``, ``log_plan``,
``log_acquisition``, ``log_recorded``, ``log_calibration``, ``log_truth``, ``close``)."""

from __future__ import annotations


class FanOut:
    """Calls each sink's ``log_*`` method in turn, and ``close`` on every sink even if one fails. Any other
    attribute (``enabled``, ``path``) is the first sink's; ``elapsed_s`` is the sum over the sinks."""

    def __init__(self, first, *others):
        self.sinks = (first, *others)

    def __getattr__(self, name):
        if not name.startswith("log_"):
            return getattr(self.sinks[0], name)

        def call(*args, **kwargs):
            for sink in self.sinks:
                getattr(sink, name)(*args, **kwargs)

        return call

    @property
    def elapsed_s(self) -> float:
        return sum(sink.elapsed_s for sink in self.sinks)

    def close(self) -> None:
        def close_from(k: int) -> None:
            if k < len(self.sinks):
                try:
                    self.sinks[k].close()
                finally:
                    close_from(k + 1)

        close_from(0)
