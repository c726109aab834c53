from datetime import UTC, datetime

from nmp.client.audit import chain_faults
from nmp.contract.api import Commit


def commit(seq: int, base: str | None, etag: str) -> Commit:
    return Commit(
        seq=seq, map_id="m", tx=0, ty=0, base_etag=base, etag=etag, writer="w", time=datetime.now(UTC), sha256="0"
    )


def test_a_linear_chain_has_no_faults():
    assert chain_faults([commit(1, None, "a"), commit(2, "a", "b"), commit(3, "b", "c")]) == (0, 0)


def test_two_writes_on_one_base_are_a_fork():
    forks, broken = chain_faults([commit(1, None, "a"), commit(2, "a", "b"), commit(3, "a", "c")])
    assert forks == 1 and broken == 1


def test_a_commit_not_built_on_its_predecessor_breaks_the_chain():
    assert chain_faults([commit(1, None, "a"), commit(2, "zzz", "b")]) == (0, 1)
    assert chain_faults([commit(1, "a", "b")]) == (0, 1)  # the first commit must be a create
