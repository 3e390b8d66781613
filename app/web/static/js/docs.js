// Starts Swagger UI on /docs (a file, not an inline script, so that the page's CSP allows scripts from
// this origin only). The validator badge is off: it would send the schema to a third-party host.
window.ui = SwaggerUIBundle({
  url: "/openapi.json",
  dom_id: "#swagger-ui",
  deepLinking: true,
  validatorUrl: null,
  presets: [SwaggerUIBundle.presets.apis, SwaggerUIBundle.SwaggerUIStandalonePreset],
  layout: "BaseLayout",
});
