"""``cmm security keystore DIR``: an SROS2 keystore for the stack (docs/security.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ._common import CliError, emit


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser('security', help='DDS security (SROS2) for the stack')
    ssub = p.add_subparsers(dest='security_command', metavar='SECURITY_COMMAND')
    ssub.required = True
    k = ssub.add_parser('keystore', help='write an SROS2 keystore: CA, one enclave per '
                                         'process, governance, permissions from the topic table')
    k.add_argument('dir', type=Path, help='new (or empty) directory')
    k.add_argument('--namespace', default='', help='namespace the stack runs in (default none)')
    k.add_argument('--domains', default='0-230', metavar='MIN-MAX',
                   help='ROS domain ids covered (default 0-230)')
    k.add_argument('--days', type=int, default=3650, help='validity (default 3650)')
    k.add_argument('--json', action='store_true', help='machine-readable output')
    k.set_defaults(func=_keystore)


def _keystore(args: argparse.Namespace) -> int:
    from ..keystore import KeystoreError, write_keystore
    lo, sep, hi = args.domains.partition('-')
    try:
        domains = (int(lo), int(hi if sep else lo))
    except ValueError:
        raise CliError(f'--domains must look like 0-230, got {args.domains!r}') from None
    try:
        enclaves = write_keystore(args.dir, namespace=args.namespace, domains=domains,
                                  days=args.days)
    except KeystoreError as exc:
        raise CliError(str(exc)) from None
    lines = [f'keystore: {args.dir}', 'enclaves:', *[f'  {e}' for e in enclaves], '',
             f'use: ROS_SECURITY_KEYSTORE={args.dir} ROS_SECURITY_ENABLE=true '
             'ROS_SECURITY_STRATEGY=Enforce <node> --ros-args --enclave /cmm/<node>',
             'needs a Fast DDS built with its security plugins (not the PyPI one): '
             'docs/security.md']
    emit(args, '\n'.join(lines), {'keystore': str(args.dir), 'enclaves': enclaves})
    return 0
