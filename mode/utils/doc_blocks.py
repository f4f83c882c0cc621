"""Generated blocks of a Markdown document: the text between `<!-- <PREFIX>:<key> -->` and
`<!-- /<PREFIX>:<key> -->`, rewritten by the report scripts from committed result files."""

from __future__ import annotations


def replace_blocks(body: str, texts: dict[str, str], prefix: str, doc: str) -> str:
    """`body` with each block `key` replaced by texts[key]; SystemExit naming `doc` when a
    block's markers are missing."""
    for key, text in texts.items():
        begin, end = f"<!-- {prefix}:{key} -->", f"<!-- /{prefix}:{key} -->"
        if begin not in body or end not in body:
            raise SystemExit(f"{doc} has no {begin} ... {end} block")
        start, stop = body.index(begin) + len(begin), body.index(end)
        body = body[:start] + "\n" + text + "\n" + body[stop:]
    return body


def marked_keys(body: str, prefix: str) -> list[str]:
    """The block keys `body` marks."""
    return [part.split(" -->")[0] for part in body.split(f"<!-- {prefix}:")[1:]]
