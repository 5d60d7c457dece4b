// MathJax 3 settings for pymdownx.arithmatex (generic mode): \( \) inline, \[ \] display.
window.MathJax = {
  tex: { inlineMath: [["\\(", "\\)"]], displayMath: [["\\[", "\\]"]], processEscapes: true },
  options: { ignoreHtmlClass: ".*|", processHtmlClass: "arithmatex" },
  chtml: { fontURL: new URL("../assets/mathjax/output/chtml/fonts/woff-v2", document.currentScript.src).href },
};
// mkdocs-material's instant navigation swaps pages without reloading: typeset each new one
if (window.document$) { document$.subscribe(() => { if (window.MathJax.typesetPromise) MathJax.typesetPromise(); }); }
