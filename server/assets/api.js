// Renders /api/v1/openapi.json as a page: one block per operation (parameters, responses),
// then the schemas. No framework, no CDN: the server embeds this file.

const $ = (id) => document.getElementById(id);

/** An element `tag` with text `text` (never parsed as HTML) and class `className`. */
function el(tag, text = "", className = "") {
  const node = document.createElement(tag);
  if (text) node.textContent = text;
  if (className) node.className = className;
  return node;
}

/** A short type label of a schema object: `string`, `[number]`, `MapView`, `integer | null`. */
export function typeLabel(schema) {
  if (!schema) return "";
  if (schema.$ref) return schema.$ref.split("/").pop();
  if (schema.oneOf || schema.anyOf) return (schema.oneOf ?? schema.anyOf).map(typeLabel).join(" | ");
  const type = Array.isArray(schema.type) ? schema.type.join(" | ") : schema.type ?? "object";
  if (schema.items) return `[${typeLabel(schema.items)}]`;
  return schema.format ? `${type} (${schema.format})` : type;
}

function table(headings, rows) {
  const t = el("table");
  const head = t.insertRow();
  for (const h of headings) head.appendChild(el("th", h));
  for (const row of rows) {
    const tr = t.insertRow();
    for (const cell of row) tr.appendChild(el("td", cell));
  }
  return t;
}

function renderOperation(path, method, op) {
  const block = el("section", "", "operation");
  block.id = `${method}-${path}`.replace(/[^A-Za-z0-9-]/g, "_");
  const h = el("h2");
  h.appendChild(el("span", method, "method"));
  h.appendChild(el("span", path, "path"));
  block.appendChild(h);
  if (op.summary) block.appendChild(el("p", op.summary));
  if (op.description && op.description !== op.summary) block.appendChild(el("p", op.description, "muted"));
  const params = op.parameters ?? [];
  if (params.length) {
    block.appendChild(el("h3", "Parameters"));
    block.appendChild(table(["name", "in", "type", "required", "description"], params.map((p) => [
      p.name, p.in, typeLabel(p.schema), p.required ? "yes" : "no", p.description ?? "",
    ])));
  }
  const responses = Object.entries(op.responses ?? {});
  if (responses.length) {
    block.appendChild(el("h3", "Responses"));
    block.appendChild(table(["status", "content", "description"], responses.map(([status, r]) => [
      status,
      Object.entries(r.content ?? {}).map(([type, c]) => `${type} ${typeLabel(c.schema)}`.trim()).join(", "),
      r.description ?? "",
    ])));
  }
  return block;
}

function render(doc) {
  $("title").textContent = `${doc.info?.title ?? "API"} ${doc.info?.version ?? ""}`;
  if (doc.info?.description) $("summary").prepend(el("span", `${doc.info.description} `));
  const operations = $("operations");
  operations.replaceChildren();
  for (const [path, item] of Object.entries(doc.paths ?? {})) {
    for (const [method, op] of Object.entries(item)) {
      const block = renderOperation(path, method, op);
      operations.appendChild(block);
      const link = el("a", `${method.toUpperCase()} ${path}`);
      link.href = `#${block.id}`;
      $("toc").appendChild(link);
    }
  }
  const schemas = Object.entries(doc.components?.schemas ?? {});
  if (schemas.length) $("schemas").appendChild(el("h2", "Schemas"));
  for (const [name, schema] of schemas) {
    const block = el("section", "", "operation");
    block.id = `schema-${name}`;
    block.appendChild(el("h3", name));
    if (schema.description) block.appendChild(el("p", schema.description, "muted"));
    const props = Object.entries(schema.properties ?? {});
    if (props.length) {
      const required = new Set(schema.required ?? []);
      block.appendChild(table(["field", "type", "required", "description"], props.map(([field, s]) => [
        field, typeLabel(s), required.has(field) ? "yes" : "no", s.description ?? "",
      ])));
    } else {
      block.appendChild(el("pre", JSON.stringify(schema, null, 2)));
    }
    $("schemas").appendChild(block);
  }
}

fetch("/api/v1/openapi.json")
  .then((response) => {
    if (!response.ok) throw new Error(`/api/v1/openapi.json: HTTP ${response.status}`);
    return response.json();
  })
  .then(render)
  .catch((error) => { $("status").textContent = `could not load the API document: ${error.message}`; });
