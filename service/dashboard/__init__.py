"""The web dashboard: a face of the service, not a second app.

Its pages (``/ui/...``, ``/`` redirects there) read the same store and result files as ``/v1`` and follow the
same ownership rules; its scripts call ``/v1`` with the session cookie. Assets are vendored (``static/vendor``),
so the dashboard and ``/docs`` (Swagger UI) work without internet.
"""
from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

from .auth import SignInRequired, sign_in_redirect
from .render import STATIC, STATIC_URL

SWAGGER = f"{STATIC_URL}/vendor/swagger-ui"


def install_dashboard(app: FastAPI) -> None:
    """Add the dashboard's routes, its static files and the offline ``/docs`` to ``app``."""
    from . import auth, live, pages

    app.mount(STATIC_URL, StaticFiles(directory=STATIC), name="ui-static")
    app.include_router(auth.router)
    app.include_router(live.router)
    app.include_router(pages.router)

    @app.exception_handler(SignInRequired)
    async def _sign_in(_request: Request, exc: SignInRequired):
        return sign_in_redirect(exc)

    @app.get("/docs", include_in_schema=False)
    def swagger_ui() -> HTMLResponse:
        """Swagger UI from the vendored swagger-ui-dist (FastAPI's default loads it from a CDN)."""
        return get_swagger_ui_html(openapi_url=app.openapi_url or "/openapi.json", title=f"{app.title} - API",
                                   swagger_js_url=f"{SWAGGER}/swagger-ui-bundle.js",
                                   swagger_css_url=f"{SWAGGER}/swagger-ui.css",
                                   swagger_favicon_url=f"{SWAGGER}/favicon-32x32.png")
