"""``gnmap changes``: the changes of the world a release detected, and mappers' decisions on them."""

from __future__ import annotations

import argparse
import getpass
import json

from cli.common import db_arg, read_engine, region_arg, row_id, write_engine


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Register this group's commands."""
    ch = sub.add_parser("changes", help="list detected changes of the world; confirm or reject them")
    csub = ch.add_subparsers(dest="changes_command", required=True)
    ls = csub.add_parser("list", help="a release's changes with their decisions (default: the latest release)")
    ls.add_argument("--release", type=row_id, default=None, help="default: the latest published release")
    region_arg(ls, "the latest release of this region")
    ls.add_argument("--all", action="store_true", help="also the rejected changes without new evidence since")
    ls.add_argument("--json", action="store_true", help="one JSON object per line instead of a table")
    db_arg(ls, sub=True)
    ls.set_defaults(func=_cmd_list)
    for verb, what in (("confirm", "the world changed there"), ("reject", "the world did not change there")):
        p = csub.add_parser(verb, help=f"record that {what} (a change id from `gnmap changes list`)")
        p.add_argument("change_id", type=row_id, help="the change's id in `gnmap changes list`")
        p.add_argument("--by", default=None, metavar="NAME", help="who decides (default: the login name)")
        p.add_argument("--comment", default="", help="why, for the next mapper")
        db_arg(p, sub=True)
        p.set_defaults(func=_cmd_review, decision=verb)
    db_arg(ch)


def _cmd_list(args: argparse.Namespace) -> int:
    from db.session import session_factory
    from service.changes import list_changes
    from service.reading import resolve_release

    engine = read_engine(args)
    release_id = resolve_release(engine, args.release, args.region, published_only=True)
    listed = list_changes(session_factory(engine), release_id, include_hidden=args.all)
    if args.json:
        for c in listed:
            print(json.dumps(c.as_dict(), ensure_ascii=False))
        return 0
    print(f"release {release_id}: {len(listed)} changes")
    print("| id | class | kind | since | lon | lat | tours before / after | status | by | comment |")
    print("|---:|---|---|---|---:|---:|---:|---|---|---|")
    for c in listed:
        d = c.as_dict()
        print(
            f"| {d['id']} | {d['category']} | {d['kind']} | {d['since']} | {d['lon_deg']} | {d['lat_deg']} |"
            f" {d['tours_before']} / {d['tours_after']} | {d['status']} | {d.get('reviewer', '')} |"
            f" {str(d.get('comment', '')).replace('|', '/').replace(chr(10), ' ')} |"
        )
    return 0


def _cmd_review(args: argparse.Namespace) -> int:
    from db.session import session_factory
    from pipeline.release.reviews import Decision
    from service.changes import review_change

    decision = Decision.CONFIRMED if args.decision == "confirm" else Decision.REJECTED
    reviewer = args.by if args.by is not None else getpass.getuser()
    listed = review_change(session_factory(write_engine(args)), args.change_id, decision, reviewer, args.comment)
    print(f"change {listed.change_id} ({listed.row.kind} {listed.row.category}): {decision.value} by {reviewer}")
    return 0
