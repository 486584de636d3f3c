"""systemd's rules for turning a unit's ``ExecStart=`` and its environment
into a process's argv and environment, written after the manual pages (and
the state machines of systemd 252's ``env-file.c``, ``extract-word.c`` and
``env-util.c`` they describe), so the deployment tests start the processes
exactly as systemd would, not as we assume it does.

- :func:`parse_environment_file`, systemd.exec(5) ``EnvironmentFile=``: lines
  ``KEY=VALUE``; ``#``/``;`` lines and lines without ``=`` are ignored; an
  unquoted value keeps its interior whitespace (leading/trailing dropped),
  backslash keeps the next character, a trailing backslash continues the
  line, quotes after the first character are literal; a ``'``-quoted value
  is verbatim (no escapes, may span lines); a ``"``-quoted value knows the
  shell's escapes ``\\" \\\\ \\` \\$`` (and line continuation).
- :func:`split_words`, the word splitting of unit settings and of ``$VAR``:
  whitespace separates, quotes anywhere group and are removed, backslash
  escapes (C escapes on ``ExecStart=`` lines).
- :func:`expand_exec`, systemd.service(5) "Command lines": specifiers
  (``%i`` ...) are resolved when the unit is loaded, the line is split into
  words, then at exec time ``$VAR`` as a word of its own becomes the value
  split at whitespace with "quotes respected when splitting into words, and
  afterwards removed" (an unset one: no words), ``${VAR}`` anywhere in a word
  is the exact value in that word (``${VAR:-default}``, ``${VAR:+alt}``), and
  ``$$`` is a literal ``$``.
"""

from __future__ import annotations

import re

WHITESPACE = " \t\n\r"
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")


class SystemdSyntaxError(ValueError):
    """A unit or environment file systemd would reject."""


def parse_environment_file(text: str) -> dict[str, str]:
    """``EnvironmentFile=`` contents -> {name: value} (systemd.exec(5))."""
    env: dict[str, str] = {}
    key = value = ""
    state = "PRE_KEY"
    last_ws = -1  # start of the trailing whitespace of an unquoted value

    def push() -> None:
        k = key.strip(WHITESPACE)
        if not _NAME.match(k):
            raise SystemdSyntaxError(f"invalid variable name {k!r} in an environment file")
        env[k] = value

    i = 0
    text += "\n"
    while i < len(text):
        c = text[i]
        if state == "PRE_KEY":
            if c in "#;":
                state = "COMMENT"
            elif c not in WHITESPACE:
                state, key = "KEY", c
        elif state == "KEY":
            if c == "\n":
                state, key = "PRE_KEY", ""  # no "=": ignored
            elif c == "=":
                state, value, last_ws = "PRE_VALUE", "", -1
            else:
                key += c
        elif state == "PRE_VALUE":
            if c == "\n":
                push()
                state, key = "PRE_KEY", ""
            elif c == "'":
                state = "SINGLE"
            elif c == '"':
                state = "DOUBLE"
            elif c == "\\":
                state = "VALUE_ESCAPE"
            elif c not in WHITESPACE:
                state, value, last_ws = "VALUE", value + c, -1
        elif state == "VALUE":
            if c == "\n":
                if last_ws >= 0:
                    value = value[:last_ws]
                push()
                state, key = "PRE_KEY", ""
            elif c == "\\":
                state, last_ws = "VALUE_ESCAPE", -1
            else:
                if c in WHITESPACE:
                    last_ws = len(value) if last_ws < 0 else last_ws
                else:
                    last_ws = -1
                value += c
        elif state == "VALUE_ESCAPE":
            state = "VALUE"
            if c != "\n":  # backslash-newline continues the line
                value += c
        elif state == "SINGLE":
            if c == "'":
                state = "PRE_VALUE"
            else:
                value += c
        elif state == "DOUBLE":
            if c == '"':
                state = "PRE_VALUE"
            elif c == "\\":
                state = "DOUBLE_ESCAPE"
            else:
                value += c
        elif state == "DOUBLE_ESCAPE":
            state = "DOUBLE"
            if c in '"\\`$':
                value += c
            elif c != "\n":
                value += "\\" + c
        elif state == "COMMENT":
            if c == "\\":
                state = "COMMENT_ESCAPE"
            elif c == "\n":
                state = "PRE_KEY"
        elif state == "COMMENT_ESCAPE":
            state = "COMMENT"
        i += 1
    if state in ("SINGLE", "DOUBLE", "DOUBLE_ESCAPE"):
        raise SystemdSyntaxError("unterminated quote in an environment file")
    return env


_C_ESCAPES = {"a": "\a", "b": "\b", "f": "\f", "n": "\n", "r": "\r", "t": "\t", "v": "\v",
              "\\": "\\", '"': '"', "'": "'", "s": " "}


def split_words(text: str, *, c_escapes: bool = False, relax: bool = False) -> list[str]:
    """Words of a setting (extract_first_word with EXTRACT_UNQUOTE).

    Quotes open anywhere in a word and are removed; ``c_escapes`` (ExecStart
    lines): ``\\n``, ``\\t``, ``\\xNN`` ... are C escapes, else a backslash keeps
    the next character; ``relax``: an unterminated quote or trailing
    backslash is accepted (as systemd does when splitting ``$VAR``).
    """
    words: list[str] = []
    i, n = 0, len(text)
    while True:
        while i < n and text[i] in WHITESPACE:
            i += 1
        if i >= n:
            return words
        word, quote = "", ""
        while i < n:
            c = text[i]
            if quote:
                if c == quote:
                    quote = ""
                elif c == "\\":
                    i += 1
                    if i >= n:
                        break
                    word += _escape(text, i, c_escapes)
                    i += _escape_len(text, i, c_escapes) - 1
                else:
                    word += c
            elif c in "'\"":
                quote = c
            elif c == "\\":
                i += 1
                if i >= n:
                    if not relax:
                        raise SystemdSyntaxError(f"trailing backslash in {text!r}")
                    break
                word += _escape(text, i, c_escapes)
                i += _escape_len(text, i, c_escapes) - 1
            elif c in WHITESPACE:
                break
            else:
                word += c
            i += 1
        if quote and not relax:
            raise SystemdSyntaxError(f"unterminated quote in {text!r}")
        words.append(word)


def _escape(text: str, i: int, c_escapes: bool) -> str:
    c = text[i]
    if not c_escapes:
        return c
    if c in _C_ESCAPES:
        return _C_ESCAPES[c]
    if c == "x" and re.match(r"[0-9a-fA-F]{2}", text[i + 1:i + 3]):
        return chr(int(text[i + 1:i + 3], 16))
    raise SystemdSyntaxError(f"unknown escape \\{c} in {text!r}")


def _escape_len(text: str, i: int, c_escapes: bool) -> int:
    return 3 if c_escapes and text[i] == "x" else 1


def parse_environment_setting(value: str) -> dict[str, str]:
    """``Environment=A=1 "B=two words"`` -> {A: 1, B: two words}."""
    env = {}
    for word in split_words(value, c_escapes=True):
        name, sep, val = word.partition("=")
        if not sep or not _NAME.match(name):
            raise SystemdSyntaxError(f"Environment=: {word!r} is not NAME=VALUE")
        env[name] = val
    return env


def resolve_specifiers(text: str, unit_name: str, instance: str | None) -> str:
    """``%i %I %n %N %p %%`` of systemd.unit(5) (the ones our units may use)."""
    prefix = unit_name.split("@", 1)[0] if "@" in unit_name else unit_name.rsplit(".", 1)[0]
    table = {"i": instance or "", "I": instance or "", "n": unit_name, "N": unit_name.rsplit(".", 1)[0],
             "p": prefix, "%": "%"}

    def one(m: re.Match[str]) -> str:
        if m.group(1) not in table:
            raise SystemdSyntaxError(f"specifier %{m.group(1)} is not modelled by this test")
        return table[m.group(1)]

    return re.sub(r"%(.)", one, text)


def _replace_env(word: str, env: dict[str, str]) -> str:
    """``${VAR}``, ``${VAR:-default}``, ``${VAR:+alt}`` and ``$$`` inside a word."""
    out, i, n = "", 0, len(word)
    while i < n:
        if word.startswith("$$", i):
            out, i = out + "$", i + 2
        elif word.startswith("${", i):
            end = word.find("}", i)
            if end < 0:
                return out + word[i:]  # unterminated: kept as it is
            body = word[i + 2:end]
            name, op, alt = re.match(r"([^:]*)(?::([-+]))?(.*)", body, re.S).groups()
            value = env.get(name)
            if op == "-":
                out += value if value else alt
            elif op == "+":
                out += alt if value else ""
            else:
                out += value or ""
            i = end + 1
        else:
            out, i = out + word[i], i + 1
    return out


def expand_exec(line: str, env: dict[str, str], *, unit_name: str, instance: str | None = None) -> list[str]:
    """The argv systemd executes for one ``ExecStart=`` line (systemd.service(5))."""
    words = split_words(resolve_specifiers(line, unit_name, instance), c_escapes=True)
    if not words:
        raise SystemdSyntaxError("empty ExecStart=")
    prefixes = re.match(r"[-@:+!]*", words[0]).group(0)
    words[0] = words[0][len(prefixes):]
    if "@" in prefixes:
        raise SystemdSyntaxError("ExecStart=@ (argv[0] override) is not modelled by this test")
    if ":" in prefixes:  # no environment variable substitution
        return words
    argv: list[str] = []
    for word in words:
        if word.startswith("$") and word[1:2] not in ("{", "$") and len(word) > 1:
            value = env.get(word[1:])
            if value is not None:
                argv.extend(split_words(value, relax=True))
        else:
            argv.append(_replace_env(word, env))
    return argv


def parse_unit(text: str) -> dict[str, dict[str, list[str]]]:
    """Unit file -> {section: {key: [values]}} (keys may repeat; ``\\`` continues a line)."""
    sections: dict[str, dict[str, list[str]]] = {}
    current = None
    text = re.sub(r"\\\n", " ", text)
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], {})
            continue
        if current is None or "=" not in line:
            raise SystemdSyntaxError(f"not a unit line: {raw!r}")
        key, value = (s.strip() for s in line.split("=", 1))
        current.setdefault(key, []).append(value)
    return sections
