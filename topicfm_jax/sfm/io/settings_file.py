"""An HDF5 file that carries the settings its content was made with (the raw-match store, the localization's
query record, the retrieval's descriptors): opened for adding, the file's settings compared with the run's, and
a file made with other settings refused (or started again, where its content is cheap to make again)."""

from __future__ import annotations

import json
from pathlib import Path

import h5py

from topicfm_jax.sfm.errors import SfmInputError


def settings_diff(old: dict, new: dict) -> list[str]:
    """The keys whose values differ between two settings dicts (a key missing on one side differs)."""
    return sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))


class SettingsFile:
    """An HDF5 file (`file`) whose attrs["settings"] (JSON) are the settings its content was made with.

    `settings`: the run's (JSON-able; normalised through JSON); mode: h5py's ("a" to add, "r" to read).
    A file with other settings is refused (`refuse`: SfmInputError from `mismatch`, which names the keys that
    differ) or, with refuse=False, emptied and started again (`restarted` True). An empty `settings` accepts
    any file and takes its settings. `damaged`: what to do with a file HDF5 cannot open: "refuse" (an error
    naming it) or "restart" (delete it). Use as a context manager."""

    what = "content"  # what the file holds, for the messages
    kind = "settings"  # the file's kind: "not a <kind> file of this package"
    again = "run again"  # what makes the content again

    def __init__(self, path: str | Path, settings: dict, mode: str = "a", refuse: bool = True,
                 damaged: str = "refuse"):
        self.path = Path(path)
        self.settings = json.loads(json.dumps(settings, sort_keys=True))
        self.restarted = False
        if mode != "r":
            self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self.file = h5py.File(self.path, mode)
        except OSError as e:
            if damaged != "restart" or mode == "r":
                raise SfmInputError(f"cannot open {self.path} ({e}); if a run was killed while writing it, "
                                    f"delete it and {self.again}") from None
            self.path.unlink()  # damaged (a kill while HDF5 wrote its metadata): start again
            self.file = h5py.File(self.path, mode)
        old = self.file.attrs.get("settings")
        if old is None:
            if mode == "r":
                self.file.close()
                raise SfmInputError(f"{self.path} has no settings: not a {self.kind} file of this package")
            self.file.attrs["settings"] = json.dumps(self.settings, sort_keys=True)
            return
        old = json.loads(old)
        if not self.settings or old == self.settings:
            self.settings = old
            return
        if refuse:
            self.file.close()
            raise self.mismatch(settings_diff(old, self.settings))
        self.file.close()
        self.file = h5py.File(self.path, "w")
        self.restarted = True
        self.file.attrs["settings"] = json.dumps(self.settings, sort_keys=True)

    def mismatch(self, diff: list[str]) -> SfmInputError:
        return SfmInputError(f"{self.path} holds {self.what} made with other settings ({', '.join(diff)} differ); "
                             f"use another output folder, or delete the file to {self.again}")

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self.file.id.valid:
            self.file.close()


__all__ = ["settings_diff", "SettingsFile"]
