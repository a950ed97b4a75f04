"""Tests of the HTTP layer shared by the remote service clients."""

import logging

import pytest

import fakes_novaplan_services as fakes
from novaplan_drake.backends.protocols import (
    BackendResponseError,
    BackendTimeoutError,
    BackendUnavailableError,
)
from novaplan_drake.backends.remote.http import HttpConfig, ServiceHttpClient


def make_client(url, sleeps=None, **overrides):
    # Generous timeouts: the fake service is local, but a loaded machine
    # (benchmarks beside the suite) can delay its replies by seconds. The
    # timeout test sets its own.
    settings = dict(connect_timeout_s=10.0, request_timeout_s=20.0,
                    max_attempts=3, retry_backoff_s=0.01)
    settings.update(overrides)
    recorder = sleeps.append if sleeps is not None else (lambda s: None)
    return ServiceHttpClient("test service", url, HttpConfig(**settings),
                             sleep=recorder)


@pytest.fixture
def service():
    with fakes.FakeVideoService() as fake:
        yield fake


def test_get_json_happy_path(service):
    """A 2xx JSON object reply comes back as a dict."""
    with make_client(service.url) as client:
        assert client.get_json("/health")["contract_version"] == 3


def test_retry_status_is_retried_with_doubling_backoff(service):
    """503 replies are retried, each wait twice the previous one."""
    service.inject("health", fakes.Fault(status=503, times=2))
    sleeps = []
    with make_client(service.url, sleeps) as client:
        assert client.get_json("/health")["status"] == "ok"
    assert len(service.requests_to("health")) == 3
    assert sleeps == pytest.approx([0.01, 0.02])


def test_retry_status_exhausted_is_unavailable(service):
    """A service that keeps answering 503 gives BackendUnavailableError
    with the status, the path and the attempt count."""
    service.inject("health", fakes.Fault(status=503, times=None))
    with make_client(service.url, max_attempts=2) as client:
        with pytest.raises(BackendUnavailableError) as info:
            client.get_json("/health")
    error = info.value
    assert error.status == 503
    assert error.service == "test service"
    assert error.endpoint == "GET /health"
    assert "after 2 attempts" in str(error)
    assert len(service.requests_to("health")) == 2


def test_unreachable_service_is_unavailable():
    """A closed port gives BackendUnavailableError naming the URL, after
    the configured attempts."""
    fake = fakes.FakeVideoService().start()
    url = fake.url
    fake.stop()
    sleeps = []
    with make_client(url, sleeps, max_attempts=2) as client:
        with pytest.raises(BackendUnavailableError) as info:
            client.get_json("/health")
    assert "cannot connect" in str(info.value)
    assert url in str(info.value)
    assert len(sleeps) == 1


def test_dropped_connection_on_get_is_retried(service):
    """A GET whose connection drops without a reply is retried."""
    service.inject("health", fakes.Fault(disconnect=True, times=1))
    with make_client(service.url) as client:
        assert client.get_json("/health")["status"] == "ok"
    assert len(service.requests_to("health")) == 2


def test_dropped_connection_on_post_is_not_retried(service):
    """A POST whose connection drops is not repeated (it may have started
    a job) and gives BackendUnavailableError."""
    service.inject("submit", fakes.Fault(disconnect=True, times=None))
    with make_client(service.url) as client:
        with pytest.raises(BackendUnavailableError) as info:
            client.post_json("/submit", {"mode": "full"})
    assert "POST /submit" in str(info.value)
    assert len(service.requests_to("submit")) == 1


def test_slow_reply_times_out_without_retry(service):
    """A reply slower than request_timeout_s gives BackendTimeoutError and
    is not retried."""
    service.inject("health", fakes.Fault(delay_s=0.6, times=None))
    with make_client(service.url, request_timeout_s=0.2) as client:
        with pytest.raises(BackendTimeoutError) as info:
            client.get_json("/health")
    assert "no reply within 0.2 s" in str(info.value)
    assert len(service.requests_to("health")) == 1


def test_error_status_names_status_and_detail(service):
    """A 4xx reply gives BackendResponseError with the status and the
    service's own detail text."""
    service.inject("health", fakes.Fault(
        status=409, body=b'{"detail": "detector differs"}'))
    with make_client(service.url) as client:
        with pytest.raises(BackendResponseError) as info:
            client.get_json("/health")
    assert info.value.status == 409
    assert "detector differs" in str(info.value)
    assert "HTTP 409" in str(info.value)


def test_accepted_status_is_returned(service):
    """A status listed in accept_statuses is returned, not raised."""
    with make_client(service.url) as client:
        response = client.request("GET", "/nowhere", accept_statuses=(404,))
    assert response.status_code == 404


def test_malformed_json_reply(service):
    """A 200 reply that is not JSON gives BackendResponseError saying so."""
    service.inject("health", fakes.Fault(body=b"{not json"))
    with make_client(service.url) as client:
        with pytest.raises(BackendResponseError,
                           match="malformed JSON reply"):
            client.get_json("/health")


def test_non_object_json_reply(service):
    """A JSON reply that is not an object is refused, naming its type."""
    service.inject("health", fakes.Fault(body=b"[1, 2]"))
    with make_client(service.url) as client:
        with pytest.raises(BackendResponseError, match="got list"):
            client.get_json("/health")


def test_require_field_names_missing_and_mistyped_fields(service):
    """require_field names a missing field and a field of the wrong type."""
    with make_client(service.url) as client:
        with pytest.raises(BackendResponseError,
                           match="missing the field 'outer.job_id'"):
            client.require_field({}, "outer.job_id", "POST /submit")
        with pytest.raises(BackendResponseError,
                           match="'job_id' should be str, got int"):
            client.require_field({"job_id": 3}, "job_id", "POST /submit",
                                 str)


def test_one_log_line_per_attempt_without_payloads(service, caplog):
    """Each HTTP attempt logs one line with method, path and outcome, and
    never the request body."""
    service.inject("submit", fakes.Fault(status=503, times=1))
    caplog.set_level(logging.DEBUG, logger="novaplan_drake.backends.remote")
    with make_client(service.url) as client:
        client.post_json("/submit", {"mode": "full",
                                     "first_frame_base64": "SECRETPIXELS"})
    lines = [r.getMessage() for r in caplog.records
             if r.name == "novaplan_drake.backends.remote"]
    assert len(lines) == 2
    assert all("POST /submit" in line for line in lines)
    assert not any("SECRETPIXELS" in line for line in lines)


def test_config_rejects_bad_values():
    """HttpConfig refuses zero attempts and non-positive timeouts."""
    with pytest.raises(ValueError, match="max_attempts"):
        HttpConfig(max_attempts=0)
    with pytest.raises(ValueError, match="timeouts"):
        HttpConfig(request_timeout_s=0.0)
