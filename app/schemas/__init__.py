"""The API contract, as pydantic models (``docs/api.md``; the OpenAPI document,
``openapi/openapi.json``, is generated from them): what a client sends (:mod:`.requests`), what
it is answered (:mod:`.answers`) and what ``GET /info`` says (:mod:`.info`)."""
