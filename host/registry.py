"""Registry of the controllers, shapers, plants and limits users upload, persisted as files.

Storage: one YAML file per object, ``<root>/<plural>/<name>.yaml`` (``controllers``,
``shapers``, ``plants``, ``limits``: :func:`plural`), written
atomically (temporary file, fsync, ``os.replace``). Files rather than SQLite
because the objects *are* user files: what is stored is the validated document
in the same YAML a user writes (``lsctl deploy`` can take it back, ``git`` can
version the directory, a human can read it), there is one writer (the host
process) and a few dozen small objects, so no query engine, migration or lock
is needed, and a crash mid-write leaves the old file, never half a new one.

Names are checked against the schema's name pattern before any path is built
from them, so no request reaches the filesystem unchecked.
"""

from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path
from typing import Any

import yaml

from common.errors import NotFoundError, ValidationError
from common.schemas import (
    ControllerFile,
    FileModel,
    LimitsFile,
    PlantFile,
    ShaperFile,
    dump_yaml,
    load_document,
    parse_document,
)

__all__ = ["KINDS", "Registry", "parse_upload", "plural", "validate_name"]

#: Kinds the registry holds and their schema classes.
KINDS: dict[str, type[FileModel]] = {
    "controller": ControllerFile,
    "shaper": ShaperFile,
    "plant": PlantFile,
    "limits": LimitsFile,
}


def plural(kind: str) -> str:
    """The collection name of ``kind``: its directory and REST path (``limits`` stays)."""
    return kind if kind.endswith("s") else f"{kind}s"


_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,62}$")


def validate_name(name: str, field: str = "name") -> str:
    """Return ``name`` if it is a valid object name (and so a safe file name)."""
    if not isinstance(name, str) or not _NAME.match(name) or ".." in name:
        raise ValidationError(
            f"{field} {name!r} must be 1-63 characters of A-Z a-z 0-9 _ . - "
            "starting with a letter or digit (no '..')",
            field=field,
        )
    return name


class _NoAliasLoader(yaml.SafeLoader):
    """Safe loader that refuses aliases: no file of ours needs them, and a few
    nested aliases ("billion laughs") make validation walk an exponential tree."""

    def compose_node(self, parent, index):  # type: ignore[no-untyped-def]
        if self.check_event(yaml.AliasEvent):
            mark = self.peek_event().start_mark
            raise yaml.composer.ComposerError(
                None, None, "YAML aliases (*name) are not accepted", mark
            )
        return super().compose_node(parent, index)


def parse_upload(body: bytes, kind: str) -> FileModel:
    """Validate an uploaded YAML or JSON document of ``kind``.

    A document without ``kind`` is taken to be of the endpoint's kind.

    Raises
    ------
    ValidationError
        Not UTF-8, not YAML/JSON, more than one document, wrong kind, or any
        schema violation (the message names the field and the bound).
    """
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ValidationError(f"body is not UTF-8 text: {err}", field="body") from err
    try:
        docs = [d for d in yaml.load_all(text, Loader=_NoAliasLoader) if d is not None]
    except yaml.YAMLError as err:
        raise ValidationError(f"body is not valid YAML or JSON: {err}", field="body") from err
    except RecursionError as err:
        raise ValidationError("body is nested too deeply", field="body") from err
    if len(docs) != 1:
        raise ValidationError(
            f"body must hold exactly one {kind} document, found {len(docs)}", field="body"
        )
    data = docs[0]
    if isinstance(data, dict) and "kind" not in data:
        data = {"kind": kind, **data}
    return parse_document(data, expected_kind=kind)


class Registry:
    """Controllers, shapers, plants and limits by name, persisted under ``root``.

    Parameters
    ----------
    root : Path
        Directory of the registry (created if missing).
    """

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        for kind in KINDS:
            (self.root / plural(kind)).mkdir(parents=True, exist_ok=True)

    def _path(self, kind: str, name: str) -> Path:
        if kind not in KINDS:
            raise ValidationError(f"kind {kind!r} is not one of {', '.join(KINDS)}", field="kind")
        return self.root / plural(kind) / f"{validate_name(name)}.yaml"

    def put(self, doc: FileModel) -> bool:
        """Store ``doc`` under its kind and name (replacing one of the same name).

        Returns
        -------
        bool
            True when the name was new.
        """
        kind = doc.kind  # type: ignore[attr-defined]
        path = self._path(kind, doc.name)
        created = not path.exists()
        text = dump_yaml(doc)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=".yaml")
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return created

    def get(self, kind: str, name: str) -> FileModel:
        """The stored document ``name`` of ``kind``.

        Raises
        ------
        NotFoundError
            No such object; the message lists the known names.
        """
        path = self._path(kind, name)
        if not path.is_file():
            known = ", ".join(self.names(kind)) or "none"
            raise NotFoundError(
                f"{kind} {name!r} is not in the registry (known: {known})", field=kind
            )
        return load_document(path.read_text(encoding="utf-8"), expected_kind=kind)

    def names(self, kind: str) -> list[str]:
        """Names of the stored objects of ``kind``, sorted."""
        self._path(kind, "x")  # validates kind
        return sorted(
            p.stem for p in (self.root / plural(kind)).glob("*.yaml") if _NAME.match(p.stem)
        )

    def list(self, kind: str) -> list[dict[str, Any]]:
        """Summaries ``{"name", "kind", "modified_s", "description"}`` of ``kind``."""
        out = []
        for name in self.names(kind):
            path = self._path(kind, name)
            try:
                doc = load_document(path.read_text(encoding="utf-8"), expected_kind=kind)
            except (OSError, ValidationError):
                continue  # a file edited by hand into something invalid is not listed
            out.append(
                {
                    "name": name,
                    "kind": kind,
                    "modified_s": path.stat().st_mtime,
                    "description": getattr(doc, "description", ""),
                }
            )
        return out
