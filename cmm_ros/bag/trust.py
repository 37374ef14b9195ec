"""What a bag may make this process do: which message types, encodings and schemas.

A bag is data from elsewhere. A type name read from it is never imported as such: it
must look like ``pkg/msg/Type`` (:data:`TYPE_NAME`), the interface must be installed
(``share/<pkg>/msg/<Type>.msg`` in an ament prefix or the venv), the channel must carry
CDR, and the schema the bag stores must be the installed definition: the RIHS01 type
hash, when the bag has one, must equal the installed one, and the schema text (comments
and blank lines aside) must equal the installed ``.msg`` text with its dependencies. A
type that "lies" (a JointState schema named ``std_msgs/msg/String``) is refused.

Pure Python, no rclpy: callers import the message class only after :func:`check_topic`.
"""

from __future__ import annotations

import re
from typing import Any

from .schemas import SchemaError, find_interface_file, message_definition, type_hash

__all__ = ['UntrustedBag', 'TYPE_NAME', 'check_type_name', 'check_topic', 'normalized_schema']

#: An interface type as ROS 2 names it (REP 144 package names, CamelCase type).
TYPE_NAME = re.compile(r'^[a-z][a-z0-9_]{0,63}/msg/[A-Z][A-Za-z0-9]{0,63}$')


class UntrustedBag(ValueError):
    """A topic of a bag that this process refuses to decode or publish."""


def check_type_name(type_name: str) -> str:
    """``type_name`` if it is well formed and installed, else :class:`UntrustedBag`."""
    if not isinstance(type_name, str) or not TYPE_NAME.match(type_name):
        raise UntrustedBag(f'message type {type_name!r} is not a pkg/msg/Type name')
    try:
        find_interface_file(type_name)
    except SchemaError:
        raise UntrustedBag(f'message type {type_name} is not an installed interface '
                           '(no share/<pkg>/msg/<Type>.msg)') from None
    return type_name


def normalized_schema(text: str) -> list[str]:
    """Schema lines without comments and blank lines, whitespace collapsed (to compare).

    A line holding a constant (``=``) is kept whole: its value may contain ``#``.
    """
    out = []
    for line in text.replace('\r\n', '\n').split('\n'):
        if '=' not in line:
            line = line.split('#', 1)[0]
        line = ' '.join(line.split())
        if line:
            out.append(line)
    return out


def check_topic(info: Any) -> str:
    """Validate one recorded topic (a :class:`~cmm_ros.bag.reader.TopicInfo`).

    Returns
    -------
    str
        The type name, safe to import.

    Raises
    ------
    UntrustedBag
        Naming the topic and the problem.
    """
    topic = info.name
    try:
        type_name = check_type_name(info.type)
    except UntrustedBag as exc:
        raise UntrustedBag(f'topic {topic}: {exc}') from None
    if info.message_encoding != 'cdr':
        raise UntrustedBag(f'topic {topic}: message encoding {info.message_encoding!r}, '
                           "expected 'cdr'")
    if info.schema_encoding not in ('ros2msg', ''):
        raise UntrustedBag(f'topic {topic}: schema encoding {info.schema_encoding!r}, '
                           "expected 'ros2msg'")
    installed_hash = type_hash(type_name)
    if info.type_hash and installed_hash and info.type_hash != installed_hash:
        raise UntrustedBag(f'topic {topic}: recorded type hash {info.type_hash[:20]}... is not '
                           f'the installed {type_name} ({installed_hash[:20]}...)')
    if not info.schema_text.strip():
        raise UntrustedBag(f'topic {topic}: no schema stored for {type_name}')
    if normalized_schema(info.schema_text) != normalized_schema(message_definition(type_name)):
        raise UntrustedBag(f'topic {topic}: the stored schema is not the definition of '
                           f'{type_name} (a type that lies about itself)')
    return type_name
