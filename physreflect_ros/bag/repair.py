"""`physreflect bag repair`: finalize a recording that was killed before it closed.

Every complete chunk is recovered (CRC-checked) into a new, finalized bag; the damaged original
file is kept beside it as NAME_0.mcap.damaged, so repair never destroys data.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

from physreflect_ros.bag.errors import BagFormatError
from physreflect_ros.bag.reader import ReadReport, is_finalized, iter_messages, mcap_files
from physreflect_ros.bag.writer import BagWriter


@dataclass
class RepairReport:
    """What a repair recovered."""

    path: Path
    already_finalized: bool
    recovered: int
    per_topic: dict[str, int]
    damage: str | None
    backup: Path | None

    def summary(self) -> str:
        """One human-readable paragraph."""
        if self.already_finalized:
            return f"{self.path}: already finalized, nothing to repair"
        topics = ", ".join(f"{t}: {n}" for t, n in sorted(self.per_topic.items()))
        return (
            f"{self.path}: recovered {self.recovered} messages ({topics or 'none'}); "
            f"damage: {self.damage or 'none (missing footer/metadata only)'}; original kept as {self.backup}"
        )


def repair_bag(path: str | Path, force: bool = False) -> RepairReport:
    """Rewrite a killed or truncated bag folder into a finalized one, in place."""
    bag = Path(path)
    if not bag.is_dir():
        msg = f"{bag}: bag repair expects a bag folder"
        raise BagFormatError(msg)
    if is_finalized(bag) and not force:
        return RepairReport(bag, True, 0, {}, None, None)
    files = mcap_files(bag)
    tmp = bag.with_name(bag.name + ".repairing")
    if tmp.exists():
        shutil.rmtree(tmp)
    report = ReadReport(bag)
    with BagWriter(tmp, auto_flush=False) as writer:
        for m in iter_messages(bag, report=report):
            writer.write(m.topic, m.data, m.log_time, typename=m.typename, sequence=m.sequence)
        writer.set_custom("physreflect.repaired_from", ", ".join(f.name for f in files))
        if report.error:
            writer.set_custom("physreflect.repair_damage", report.error)
    backups = []
    for f in files:
        backup = f.with_name(f.name + ".damaged")
        f.replace(backup)
        backups.append(backup)
    (bag / "metadata.yaml").unlink(missing_ok=True)
    new_mcap = tmp / f"{tmp.name}_0.mcap"
    new_mcap.replace(bag / f"{bag.name}_0.mcap")
    meta = (tmp / "metadata.yaml").read_text().replace(f"{tmp.name}_0.mcap", f"{bag.name}_0.mcap")
    (bag / "metadata.yaml").write_text(meta)
    shutil.rmtree(tmp)
    return RepairReport(bag, False, report.messages, dict(report.per_topic), report.error, backups[0])
