"""The HTTP layer shared by the clients of NovaPlan's GPU services.

One `ServiceHttpClient` per service wraps an `httpx.Client` with the
policies every client needs, so that each service client only speaks its
contract:

- timeouts: a connect timeout and a per-reply timeout (HttpConfig);
- bounded retries, only where a retry cannot duplicate work: when the
  connection could not be made, when the service answered with a retry
  status (503 by default: it did not take the request), and when an
  idempotent GET lost its connection mid-reply;
- errors that name the service, the method and path, the HTTP status and
  the reason (`BackendTimeoutError`, `BackendUnavailableError`,
  `BackendResponseError`, from novaplan_drake.backends.protocols);
- one log line per HTTP attempt (method, path, status, seconds) at DEBUG
  level on the `novaplan_drake.backends.remote` logger; bodies are never
  logged, because they carry images and videos.
"""

# N.B. Mutable dataclass defaults are fine here: yaml_load_typed deep-copies.
# ruff: noqa: RUF009

import dataclasses as dc
import json
import logging
import time

import httpx

from novaplan_drake.backends.protocols import (
    BackendResponseError,
    BackendTimeoutError,
    BackendUnavailableError,
)

_logger = logging.getLogger("novaplan_drake.backends.remote")

# How much of an error reply's text goes into an exception message.
_MAX_DETAIL_CHARS = 300


@dc.dataclass
class HttpConfig:
    """Timeouts and retries of one service's HTTP calls."""

    # Seconds to wait for a TCP connection; short, because the services run
    # on localhost or behind a port-forward and either answer or are down.
    connect_timeout_s: float = 5.0
    # Seconds to wait for each reply (and to send each request body). The
    # services' own clients use 60 s (video), 600 s (object flow) and
    # 3600 s (hand flow, synchronous); each client's config sets its own.
    request_timeout_s: float = 60.0
    # Attempts per call (1 = no retry) when the connection fails or the
    # service answers with one of `retry_statuses`.
    max_attempts: int = 3
    # Seconds before the first retry; each further retry waits twice as long.
    retry_backoff_s: float = 1.0
    # Statuses that mean "not now, try again": the request was not taken.
    retry_statuses: list[int] = dc.field(
        default_factory=lambda: [502, 503, 504])
    # Whether to honour HTTP(S)_PROXY from the environment. Off by default:
    # the services are normally reached on localhost, where a corporate
    # proxy would only get in the way.
    use_environment_proxies: bool = False

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Raises ValueError naming a bad field. yaml_load_typed sets
        fields after construction, so the clients call this again."""
        if self.max_attempts < 1:
            raise ValueError(f"HttpConfig.max_attempts must be >= 1, got "
                             f"{self.max_attempts}")
        if self.connect_timeout_s <= 0 or self.request_timeout_s <= 0:
            raise ValueError(
                f"HttpConfig timeouts must be positive, got connect "
                f"{self.connect_timeout_s} s, request "
                f"{self.request_timeout_s} s")


def _error_detail(response: httpx.Response) -> str:
    """The reason an error reply gives, from FastAPI's {"detail": ...}, the
    video service's {"error": ...}, or the raw text."""
    try:
        payload = response.json()
    except ValueError:
        payload = None
    if isinstance(payload, dict):
        for key in ("detail", "error"):
            if key in payload:
                value = payload[key]
                text = value if isinstance(value, str) else json.dumps(value)
                return text[:_MAX_DETAIL_CHARS]
    text = response.text.strip()
    return text[:_MAX_DETAIL_CHARS] if text else "(empty body)"


class ServiceHttpClient:
    """Calls one service with timeouts, bounded retries and clear errors."""

    def __init__(self, service: str, base_url: str, config: HttpConfig,
                 *, sleep=time.sleep):
        self.service = service
        self.base_url = base_url.rstrip("/")
        self.config = config
        # Injected so that a test can observe the retry back-off without
        # waiting for it.
        self._sleep = sleep
        self._client = httpx.Client(
            base_url=self.base_url,
            timeout=httpx.Timeout(config.request_timeout_s,
                                  connect=config.connect_timeout_s),
            trust_env=config.use_environment_proxies)

    def close(self) -> None:
        self._client.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc_info):
        self.close()

    def request(self, method: str, path: str, *, json_body=None,
                accept_statuses: tuple = (),
                endpoint: str | None = None,
                job_id: str | None = None) -> httpx.Response:
        """Sends one request and returns a 2xx reply (or one whose status is
        in `accept_statuses`), retrying as HttpConfig allows.

        `endpoint` names the call in errors when the literal path would be
        unhelpful; it defaults to "METHOD path".
        """
        endpoint = endpoint or f"{method} {path}"
        attempts = self.config.max_attempts
        for attempt in range(1, attempts + 1):
            start = time.monotonic()
            retry_status = None
            try:
                response = self._client.request(method, path, json=json_body)
            except httpx.ConnectError as e:
                retry_reason = f"cannot connect to {self.base_url}: {e}"
            except httpx.ConnectTimeout:
                retry_reason = (
                    f"no connection to {self.base_url} within "
                    f"{self.config.connect_timeout_s} s")
            except httpx.TimeoutException:
                # A slow service is not made faster by asking again, and a
                # repeated POST could start a second job.
                self._log(method, path, "timeout", start)
                raise BackendTimeoutError(
                    self.service, endpoint,
                    f"no reply within {self.config.request_timeout_s} s",
                    job_id=job_id) from None
            except (httpx.RemoteProtocolError, httpx.ReadError,
                    httpx.WriteError) as e:
                reason = f"connection closed without a complete reply: {e}"
                if method != "GET":
                    # The service may have acted on the request already.
                    self._log(method, path, "disconnected", start)
                    raise BackendUnavailableError(
                        self.service, endpoint, reason,
                        job_id=job_id) from None
                retry_reason = reason
            except httpx.HTTPError as e:
                self._log(method, path, type(e).__name__, start)
                raise BackendUnavailableError(
                    self.service, endpoint, f"HTTP failure: {e}",
                    job_id=job_id) from None
            else:
                status = response.status_code
                if status in self.config.retry_statuses:
                    retry_status = status
                    retry_reason = (f"service answered {status}: "
                                    f"{_error_detail(response)}")
                elif response.is_success or status in accept_statuses:
                    self._log(method, path, status, start)
                    return response
                else:
                    self._log(method, path, status, start)
                    raise BackendResponseError(
                        self.service, endpoint, _error_detail(response),
                        status=status, job_id=job_id)
            if attempt == attempts:
                self._log(method, path, "gave up", start)
                raise BackendUnavailableError(
                    self.service, endpoint,
                    f"{retry_reason} (after {attempts} attempts)",
                    status=retry_status, job_id=job_id)
            backoff_s = self.config.retry_backoff_s * 2 ** (attempt - 1)
            self._log(method, path, f"retry in {backoff_s:.2f} s", start)
            self._sleep(backoff_s)
        raise AssertionError("unreachable")

    def get_json(self, path: str, *, endpoint: str | None = None,
                 job_id: str | None = None) -> dict:
        """GET a JSON object."""
        endpoint = endpoint or f"GET {path}"
        response = self.request("GET", path, endpoint=endpoint,
                                job_id=job_id)
        return self.decode_json_object(response, endpoint, job_id=job_id)

    def post_json(self, path: str, body: dict, *,
                  endpoint: str | None = None) -> dict:
        """POST a JSON object and return the JSON object replied."""
        endpoint = endpoint or f"POST {path}"
        response = self.request("POST", path, json_body=body,
                                endpoint=endpoint)
        return self.decode_json_object(response, endpoint)

    def decode_json_object(self, response: httpx.Response, endpoint: str,
                           *, job_id: str | None = None) -> dict:
        """The reply's JSON object, or BackendResponseError saying why not."""
        try:
            payload = response.json()
        except ValueError as e:
            raise BackendResponseError(
                self.service, endpoint, f"malformed JSON reply: {e}",
                status=response.status_code, job_id=job_id) from None
        if not isinstance(payload, dict):
            raise BackendResponseError(
                self.service, endpoint,
                f"expected a JSON object, got {type(payload).__name__}",
                status=response.status_code, job_id=job_id)
        return payload

    def require_field(self, payload: dict, name: str, endpoint: str,
                      expected_type=None, *, job_id: str | None = None):
        """payload[name], or BackendResponseError naming the missing (or
        mistyped) field. `name` may be a dotted label used in the message
        while `payload` is the innermost object."""
        key = name.rsplit(".", 1)[-1]
        if not isinstance(payload, dict) or key not in payload:
            raise BackendResponseError(
                self.service, endpoint,
                f"reply is missing the field '{name}'", job_id=job_id)
        value = payload[key]
        if expected_type is not None and not isinstance(value,
                                                        expected_type):
            expected = (expected_type.__name__
                        if isinstance(expected_type, type)
                        else " or ".join(t.__name__ for t in expected_type))
            raise BackendResponseError(
                self.service, endpoint,
                f"field '{name}' should be {expected}, got "
                f"{type(value).__name__}", job_id=job_id)
        return value

    def _log(self, method: str, path: str, outcome, start: float) -> None:
        _logger.debug("%s %s %s -> %s (%.2f s)", self.service, method, path,
                      outcome, time.monotonic() - start)
