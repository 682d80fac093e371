"""The ground_truth table: a known true class per proposal (the synthetic world, or an import marked as ground
truth), used only to score propagation. Working it out from a video's ground-truth maps is
services/labeler/groundtruth.py's job."""

from __future__ import annotations

from services.labeler.store.proposals import ProposalTables


class GroundTruthTable(ProposalTables):
    def set_ground_truth(self, mapping: dict[str, str | None]) -> int:
        """Known true class per proposal (None = background / no object): used for propagation precision."""
        for lab in mapping.values():
            if lab is not None:
                self.check_class(lab)
        self.check_ids(list(mapping))
        with self.write() as db:
            db.executemany(
                "INSERT INTO ground_truth(proposal_id, label) VALUES(?, ?) "
                "ON CONFLICT(proposal_id) DO UPDATE SET label=excluded.label",
                list(mapping.items()),
            )
        return len(mapping)

    def ground_truth(self) -> dict[str, str | None]:
        return {r[0]: r[1] for r in self.db.execute("SELECT proposal_id, label FROM ground_truth")}
