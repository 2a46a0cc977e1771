"""/docs and /redoc are served offline (Swagger UI and ReDoc files from the fastapi-offline
package, by the service itself); / links them, /ui and the OpenAPI document."""

from __future__ import annotations

import re

import pytest

URL = re.compile(r"""(?:src|href|spec-url)=["']([^"']+)["']|url:\s*'([^']+)'""")


def _urls(html: str) -> list[str]:
    return [a or b for a, b in URL.findall(html)]


@pytest.mark.parametrize(
    ("path", "wanted"),
    [
        ("/docs", {"/docs-assets/swagger-ui.css", "/docs-assets/swagger-ui-bundle.js"}),
        ("/redoc", {"/docs-assets/redoc.standalone.js"}),
    ],
)
def test_docs_reference_only_same_origin_urls(make_client, path, wanted) -> None:
    client = make_client(headers={"X-Other": "1"})  # the pages and their assets need no key
    r = client.get(path)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    urls = _urls(r.text)
    assert wanted | {"/openapi.json", "/docs-assets/favicon.png"} == set(urls)
    assert "//" not in "".join(urls) and "http" not in "".join(urls)
    assert not re.search(r"https?://|cdn", r.text, re.IGNORECASE)
    for url in urls:
        asset = client.get(url)
        assert asset.status_code == 200 and len(asset.content) > 1000, url
    assert (
        client.get("/docs-assets/swagger-ui-bundle.js")
        .headers["content-type"]
        .startswith(("text/javascript", "application/javascript"))
    )


def test_index_links_the_documents_and_the_map(make_client) -> None:
    client = make_client(headers={"X-Other": "1"})
    r = client.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    links = re.findall(r'href="([^"]+)"', r.text)
    assert links == ["/ui", "/docs", "/redoc", "/openapi.json"]
    for link in ("/docs", "/redoc", "/openapi.json"):
        assert client.get(link).status_code == 200, link
    spec = client.get("/openapi.json").json()
    assert not {"/", "/docs", "/redoc"} & set(spec["paths"])
