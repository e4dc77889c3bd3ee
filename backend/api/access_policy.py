"""Who may do what on the bench server: roles, the tokens that carry them, and the rule table
that classifies every request by method and path (issue 9, deliverable 5).

Roles are ordered: a viewer reads everything; an operator also controls, queues and records;
an admin also changes configuration and calibration and deletes data. A request is classified
here, once, by the access middleware (``backend.api.access``), so the route modules need not
know about roles: a new ``GET`` is a viewer's, a new mutating route an operator's, held back
by the control lock. The few exceptions are written in ``RULES``.

Tokens come from the bench file's ``server.auth.tokens`` (each from an environment variable, or
written in the file), from ``NEEDLEBENCH_{VIEWER,OPERATOR,ADMIN}_TOKEN``, and from ``serve
--generate-token`` (an admin token for this run, printed once). With no token at all and a
loopback bind the server is open: every local client is admin. Any other bind without an
operator or admin token is refused before anything listens.
"""

from __future__ import annotations

import enum
import hmac
import ipaddress
import re
import secrets
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from backend.config import ServerConfig

MIN_TOKEN_CHARS = 16  # a shorter secret is guessable over a LAN; generated ones have 43
ENV_TOKENS = {
    "NEEDLEBENCH_VIEWER_TOKEN": "viewer",
    "NEEDLEBENCH_OPERATOR_TOKEN": "operator",
    "NEEDLEBENCH_ADMIN_TOKEN": "admin",
}
LOOPBACK_NAMES = ("localhost", "localhost.localdomain", "ip6-localhost")
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


class Role(enum.IntEnum):
    VIEWER = 1
    OPERATOR = 2
    ADMIN = 3

    @property
    def label(self) -> str:
        return self.name.lower()

    @classmethod
    def parse(cls, text: str) -> Role:
        return cls[text.upper()]


class AccessConfigError(Exception):
    """The server's access settings are unusable (a missing token variable, a non-loopback bind
    without an operator token, ...): the server must not start."""


@dataclass(frozen=True)
class Token:
    name: str
    role: Role
    secret: str = field(repr=False)
    source: str  # where it came from, for the startup log: never the secret


@dataclass(frozen=True)
class Identity:
    """Who a request is: a token's name and role, or the anonymous client."""

    name: str
    role: Role
    via: str  # bearer, cookie, query, anonymous, open


@dataclass(frozen=True)
class AccessConfig:
    """The resolved settings the middleware enforces."""

    tokens: tuple[Token, ...]
    anonymous: Role | None
    lock_timeout_s: float
    audit_path: Path
    cors_origins: tuple[str, ...]
    bind_host: str
    warnings: tuple[str, ...] = ()

    @property
    def open(self) -> bool:
        """No token configured, loopback bind: every client is admin."""
        return not self.tokens

    def match(self, presented: str) -> Token | None:
        """The token ``presented`` is, compared in constant time with every one configured."""
        found = None
        given = presented.encode()
        for token in self.tokens:
            if hmac.compare_digest(given, token.secret.encode()):
                found = token
        return found

    def describe(self) -> str:
        """One line for the startup log (names and roles, never a secret)."""
        if self.open:
            return (
                f"access: OPEN - no token configured and bound to loopback ({self.bind_host}): "
                "every local client is admin; configure server.auth.tokens or "
                "NEEDLEBENCH_OPERATOR_TOKEN to require tokens"
            )
        names = ", ".join(f"{t.name} ({t.role.label}, {t.source})" for t in self.tokens)
        anon = self.anonymous.label if self.anonymous else "none"
        return (
            f"access: tokens required - {names}; without a token: {anon}; control lock "
            f"heartbeat {self.lock_timeout_s:g} s; audit log {self.audit_path}"
        )


def is_loopback(host: str) -> bool:
    """True for an address only this machine reaches (127.0.0.0/8, ::1, localhost)."""
    name = host.strip().strip("[]").lower()
    if name in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False  # a host name other than localhost may resolve anywhere


def generate_token() -> str:
    return secrets.token_urlsafe(32)


def _file_tokens(
    server: ServerConfig, env: Mapping[str, str], problems: list[str], warnings: list[str]
) -> list[Token]:
    tokens = []
    for i, cfg in enumerate(server.auth.tokens):
        where = f"server.auth.tokens[{i}] ({cfg.name})"
        if cfg.token_env is not None:
            secret = env.get(cfg.token_env, "")
            if not secret:
                problems.append(f"{where}: the environment variable {cfg.token_env} is not set")
                continue
            source = f"${cfg.token_env}"
        else:
            assert cfg.token is not None
            secret = cfg.token.get_secret_value()
            source = "bench file"
            warnings.append(
                f"{where}: the token is written in the bench file, which every recorded session "
                "attaches; give it through token_env instead"
            )
        tokens.append(Token(cfg.name, Role.parse(cfg.role), secret, source))
    return tokens


def _env_tokens(server: ServerConfig, env: Mapping[str, str]) -> list[Token]:
    named = {t.token_env for t in server.auth.tokens}
    return [
        Token(f"env_{role}", Role.parse(role), env[var], f"${var}")
        for var, role in ENV_TOKENS.items()
        if env.get(var) and var not in named
    ]


def _check_tokens(tokens: list[Token], problems: list[str]) -> None:
    for token in tokens:
        if len(token.secret) < MIN_TOKEN_CHARS:
            problems.append(
                f"token {token.name} ({token.source}) has {len(token.secret)} characters: give at "
                f"least {MIN_TOKEN_CHARS} (`python -c 'import secrets; "
                "print(secrets.token_urlsafe(32))'` makes one)"
            )
    secrets_seen: dict[str, str] = {}
    for token in tokens:
        other = secrets_seen.setdefault(token.secret, token.name)
        if other != token.name:
            problems.append(
                f"tokens {other} and {token.name} are the same secret: make them differ"
            )


def resolve_access(
    server: ServerConfig,
    host: str,
    port: int | None,
    env: Mapping[str, str],
    run_token: str | None = None,
) -> AccessConfig:
    """The access settings for serving ``server`` on ``host``, or every reason it must not
    start (an unset token variable, a weak or duplicated token, a non-loopback bind without an
    operator token)."""
    problems: list[str] = []
    warnings: list[str] = []
    tokens = _file_tokens(server, env, problems, warnings) + _env_tokens(server, env)
    if run_token is not None:
        tokens.append(Token("generated", Role.ADMIN, run_token, "--generate-token"))
    _check_tokens(tokens, problems)
    if not is_loopback(host) and not any(t.role >= Role.OPERATOR for t in tokens):
        problems.append(
            f"refusing to serve on {host!r} (not loopback) without an operator or admin token: "
            "anyone on the network could move the needle. Set NEEDLEBENCH_OPERATOR_TOKEN, add "
            "server.auth.tokens to the bench file, pass --generate-token, or bind 127.0.0.1"
        )
    if problems:
        raise AccessConfigError("needlebench: access control:\n  " + "\n  ".join(problems))
    auth = server.auth
    anonymous = None if auth.anonymous == "none" else Role.parse(auth.anonymous)
    return AccessConfig(
        tokens=tuple(tokens),
        anonymous=anonymous,
        lock_timeout_s=auth.lock_timeout_s,
        audit_path=Path(server.data_dir).resolve() / auth.audit_log,
        cors_origins=tuple(_origins(server, host, port)),
        bind_host=host,
        warnings=tuple(warnings),
    )


def _origins(server: ServerConfig, host: str, port: int | None) -> list[str]:
    """The console's own origins (as a browser on this machine names it) and the configured
    ones; a wildcard bind adds none: the console is then same-origin wherever it is reached."""
    origins = []
    if port:
        origins += [f"http://127.0.0.1:{port}", f"http://localhost:{port}"]
        if host not in ("0.0.0.0", "::", "", "127.0.0.1", "localhost"):
            origins.append(f"http://{host}:{port}")
    return origins + [o.rstrip("/") for o in server.cors_origins]


# -- the rule table -----------------------------------------------------------------------
@dataclass(frozen=True)
class Requirement:
    """What a request needs: a role (None: nobody's, public) and whether the control lock,
    held by someone else, holds it back. ``purpose`` goes into a refusal's detail."""

    role: Role | None
    locked: bool
    purpose: str


PUBLIC = Requirement(None, False, "public")
READ = Requirement(Role.VIEWER, False, "reading")
CONTROL = Requirement(Role.OPERATOR, True, "control")


@dataclass(frozen=True)
class Rule:
    methods: frozenset[str]
    pattern: re.Pattern[str]
    need: Requirement


def _rule(methods: str, pattern: str, need: Requirement) -> Rule:
    return Rule(frozenset(methods.split()), re.compile(pattern), need)


# first match wins; what no rule names falls to ``classify``'s defaults
RULES = (
    # liveness and "who am I": a probe and the console's login page need them without a token
    _rule("GET HEAD", r"/api/(health|auth)", PUBLIC),
    # a browser trades its bearer token for a cookie (the handler checks the token itself)
    _rule("POST DELETE", r"/api/auth/session", PUBLIC),
    # e-stop: any operator, always, whoever holds the control lock
    _rule("POST", r"/api/(controller/)?estop", Requirement(Role.OPERATOR, False, "the e-stop")),
    # the lock's own verbs decide about its holder themselves
    _rule(
        "POST DELETE",
        r"/api/control/(lock|heartbeat)",
        Requirement(Role.OPERATOR, False, "the control lock"),
    ),
    # computations that change nothing on the bench
    _rule(
        "POST",
        r"/api/(plans/validate|shape/solve)",
        Requirement(Role.VIEWER, False, "a computation"),
    ),
    # deleting data
    _rule(
        "DELETE", r"/api/recordings/[^/]+", Requirement(Role.ADMIN, False, "deleting a recording")
    ),
    # the controller's configuration: its gains and the observer's calibrated plant
    _rule(
        "PUT POST",
        r"/api/controller/(gains|observer)",
        Requirement(Role.ADMIN, True, "configuration"),
    ),
    _rule(
        "POST PUT PATCH DELETE",
        r"/api/(config|calibration)(/.*)?",
        Requirement(Role.ADMIN, True, "configuration and calibration"),
    ),
)


def classify(method: str, path: str) -> Requirement:
    """What ``method path`` needs. Outside ``/api`` and ``/ws`` (the console's files, the
    OpenAPI docs) nothing; a read under them a viewer; anything else an operator without
    anybody else's control lock, unless a rule says otherwise."""
    for rule in RULES:
        if method in rule.methods and rule.pattern.fullmatch(path):
            return rule.need
    if not (path == "/api" or path.startswith(("/api/", "/ws/"))):
        return PUBLIC
    if method in SAFE_METHODS:
        return READ
    return CONTROL
