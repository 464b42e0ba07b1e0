"""Rows chained by hash: ``walk`` stops at the first row that does not follow, ``breaks`` names every one."""

from __future__ import annotations

from shared.chain import GENESIS, Link, breaks, canonical_json, chain_hash, walk


def _chain(n: int) -> list[Link]:
    links: list[Link] = []
    prev = GENESIS
    for seq in range(1, n + 1):
        body = {"seq": seq, "prev": prev, "what": f"row {seq}", "n": 1.5}
        links.append(Link(seq, prev, chain_hash(prev, body), body))
        prev = links[-1].hash
    return links


def test_canonical_json_is_sorted_and_compact() -> None:
    assert canonical_json({"b": [1, {"d": 2, "c": "é"}], "a": 0.1}) == '{"a":0.1,"b":[1,{"c":"é","d":2}]}'


def test_a_whole_chain_holds_and_gives_its_head() -> None:
    links = _chain(4)
    check = walk(links)
    assert check.ok and check.rows == 4 and (check.head_seq, check.head_hash) == (4, links[-1].hash)
    assert list(breaks(links)) == []


def test_each_break_is_named_and_walk_stops_at_the_first() -> None:
    links = _chain(6)
    edited = Link(2, links[1].prev, links[1].hash, {**links[1].body, "what": "forged"})
    damaged = [links[0], edited, links[2], links[4], links[5]]  # row 2 edited, row 4 deleted
    check = walk(damaged)
    assert (check.broken_at, check.head_seq) == (2, 1)
    assert check.reason == "row 2 was changed after it was written: its hash does not match"
    assert [(link.seq, why) for link, why in breaks(damaged)] == [
        (2, "row 2 was changed after it was written: its hash does not match"),
        (5, "row 4 is missing (the next row is 5)")]
    # the first row gone and the second renumbered 1 in its place: it does not start the chain
    renumbered = [Link(1, links[1].prev, links[1].hash, links[1].body), *links[2:]]
    first = next(why for _, why in breaks(renumbered))
    assert first == "row 1 does not start the chain: its prev is not the 64 zeros a first row has"
