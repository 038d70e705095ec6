"""Bearer tokens with roles. Tokens are compared in constant time and never logged."""

from __future__ import annotations

import hmac
from dataclasses import dataclass
from typing import Callable

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.errors import ApiError
from service.settings import Role, Token

_bearer = HTTPBearer(auto_error=False, description="a token from the service's configuration")


@dataclass(frozen=True)
class Caller:
    name: str
    role: Role

    def may(self, role: Role) -> bool:
        return self.role.rank >= role.rank


class TokenTable:
    def __init__(self, tokens: list[Token]) -> None:
        self._tokens = [(t.token.encode(), Caller(t.name, t.role)) for t in tokens]

    def lookup(self, presented: str) -> Caller | None:
        """The caller a token belongs to. Every configured token is compared (constant time each),
        so the time taken does not tell which one, or how much of one, matched."""
        given = presented.encode()
        found = None
        for token, caller in self._tokens:
            if hmac.compare_digest(token, given):
                found = caller
        return found


def require(role: Role) -> Callable[..., Caller]:
    """A dependency: the caller, if their token's role is ``role`` or above; else 401/403."""

    def dependency(request: Request,
                   credentials: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> Caller:
        if credentials is None or credentials.scheme.lower() != "bearer":
            raise ApiError(401, "unauthenticated", "this needs a token: send 'Authorization: Bearer <token>' "
                           "(the service prints its tokens when it starts)", headers={"WWW-Authenticate": "Bearer"})
        caller = request.app.state.tokens.lookup(credentials.credentials)
        if caller is None:
            raise ApiError(401, "unauthenticated", "this token is not known to the service; check it, or ask an "
                           "admin for one", headers={"WWW-Authenticate": "Bearer"})
        if not caller.may(role):
            raise ApiError(403, "forbidden", f"{caller.name} ({caller.role.value}) may not do this: it needs the "
                           f"{role.value} role or above")
        return caller

    return dependency


viewer = require(Role.viewer)
technician = require(Role.technician)
scheduler = require(Role.scheduler)
