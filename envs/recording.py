"""A rerun recording of an environment's episodes (``record=PATH`` on the envs), through ``tools.viewer``.

The same entities as ``hemosuction run`` records (the tissue, the particles, the nozzle and tool, f(t)), each
episode under its own subtree ``world/episode-<k>`` on the ``step`` timeline (warm-up included, from 0), world 0 of a
vector env. The file is written to a temporary name and moved into place by ``close()`` (the env's ``close``), or
when the interpreter exits if the env was never closed (a script that raised, or forgot): the episodes recorded until
then are kept.
"""

from __future__ import annotations

import os
import weakref

from hemosuction.mpc import StepRecord


class EnvRecording:
    """Records world 0's episodes of an env to ``path`` (checked now: a bad path fails before any simulation)."""

    def __init__(self, path: str | os.PathLike, scene):
        from hemosuction.tools.outputs import OutputPaths
        from hemosuction.tools.viewer import EpisodeRecorder, RerunViewer

        outputs = OutputPaths()
        self.path = outputs.rrd_file("record", path)
        self._outputs = outputs
        self.viewer = RerunViewer(rrd=self.path, name="hemosuction env")
        self._finalizer = weakref.finalize(self, self.viewer.close)  # at exit, if nobody closed it
        EpisodeRecorder.log_scene(self.viewer, scene)
        self._recorder_type = EpisodeRecorder
        self.scene = scene
        self.episodes = 0
        self._recorder = None
        self._model = None

    def begin_episode(self, model) -> None:
        """Start the next episode's subtree (``model``: the worlds' model, for the frames)."""
        self._model = model
        self._recorder = self._recorder_type(self.viewer, self.scene, variant=f"episode-{self.episodes}",
                                             particle_radius=model.params.particle_radius)
        self._recorder.begin(show_mpc=False)
        self.episodes += 1

    def __call__(self, record: StepRecord) -> None:
        from hemosuction.tools.viewer import make_frame

        if self._recorder is not None:
            self._recorder.log(make_frame(record, self._model, floor=float(self.scene.tool_min[1])))

    def close(self) -> None:
        """Write the file (moved into place)."""
        self._finalizer.detach()
        self.viewer.close()

    def abort(self) -> None:
        """Give up the recording: nothing is left behind (nor a folder made for it)."""
        self._finalizer.detach()
        self.viewer.abort()
        self._outputs.cleanup()


__all__ = ["EnvRecording"]
