/*
 * avatar batch gallery: sorts the table by a column when its header button is clicked
 * (again: the other direction). Each sortable cell carries its key in data-sort: a number
 * (seconds, IoU, input order) or text; empty keys (no value) always sort last. Ties keep the
 * input order, so the result is deterministic. Inlined into the page by avatar.viewer.
 * State for tests: window.avatarGallery = {ready, rows, sortedBy, direction}.
 */
(function () {
  'use strict';
  const table = document.getElementById('gallery-table');
  const state = window.avatarGallery = { ready: false, rows: 0, sortedBy: null, direction: null };
  if (!table) return;
  const body = table.tBodies[0];
  const headers = Array.from(table.tHead.rows[0].cells);

  /** The sort key of row ``row`` in column ``col``: {empty, num, text}. */
  function keyOf(row, col, numeric) {
    const cell = row.cells[col];
    const raw = cell ? cell.getAttribute('data-sort') : null;
    if (raw === null || raw === '') return { empty: true, num: 0, text: '' };
    return { empty: false, num: numeric ? parseFloat(raw) : 0, text: raw.toLowerCase() };
  }

  function sortBy(col, direction) {
    const th = headers[col];
    const numeric = th.dataset.type === 'number';
    const rows = Array.from(body.rows);
    const sign = direction === 'descending' ? -1 : 1;
    rows.sort((a, b) => {
      const ka = keyOf(a, col, numeric), kb = keyOf(b, col, numeric);
      if (ka.empty !== kb.empty) return ka.empty ? 1 : -1;  // no value: last either way
      let c = 0;
      if (!ka.empty) {
        c = numeric ? ka.num - kb.num : (ka.text < kb.text ? -1 : ka.text > kb.text ? 1 : 0);
      }
      if (c !== 0) return sign * c;
      return Number(a.dataset.index) - Number(b.dataset.index);  // stable: input order
    });
    rows.forEach((r) => body.appendChild(r));
    headers.forEach((h) => h.removeAttribute('aria-sort'));
    th.setAttribute('aria-sort', direction);
    state.sortedBy = th.dataset.key || String(col);
    state.direction = direction;
  }

  headers.forEach((th, col) => {
    const button = th.querySelector('button');
    if (!button) return;
    button.addEventListener('click', () => {
      const next = th.getAttribute('aria-sort') === 'ascending' ? 'descending' : 'ascending';
      sortBy(col, next);
    });
  });
  state.rows = body.rows.length;
  state.sortBy = (key, direction) => {
    const col = headers.findIndex((h) => h.dataset.key === key);
    if (col >= 0) sortBy(col, direction || 'ascending');
    return col >= 0;
  };
  state.ready = true;
})();
