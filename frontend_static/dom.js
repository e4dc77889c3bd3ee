// needlebench console: the small DOM helpers every script of the page uses (the first script it
// loads; lock.js, runs.js and console.js share these globals).
"use strict";

const $ = (id) => document.getElementById(id);

function text(node, value) { if (node.textContent !== value) node.textContent = value; }

function sayIn(id, message, isError = false) {
  const box = $(id);
  box.textContent = message;
  box.classList.toggle("error", isError);
}

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") node.className = v;
    else if (k === "dataset") Object.assign(node.dataset, v);
    else node.setAttribute(k, v);
  }
  for (const c of children) node.append(c);
  return node;
}

function clockText(epochS) {
  return epochS ? new Date(epochS * 1000).toLocaleTimeString() : "—";
}
