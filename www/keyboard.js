// Held driving keys for the "you" driver: arrows or WASD. Keys are ignored while a form field
// has focus (typing a seed must not steer), and arrows do not scroll the page while driving.

const BINDINGS = {
  ArrowUp: 'throttle', KeyW: 'throttle', ArrowDown: 'brake', KeyS: 'brake',
  ArrowLeft: 'left', KeyA: 'left', ArrowRight: 'right', KeyD: 'right',
};

function typing(target) {
  const el = target instanceof Element ? target : document.activeElement;
  return Boolean(el && (el.matches('input, select, textarea') || el.isContentEditable));
}

export function trackKeys(isDriving) {
  const held = { throttle: false, brake: false, left: false, right: false };
  addEventListener('keydown', (event) => {
    const key = BINDINGS[event.code];
    if (!key || !isDriving() || typing(event.target)) return;
    held[key] = true;
    event.preventDefault();
  });
  // A release always counts, so a key let go inside a field does not stay held.
  addEventListener('keyup', (event) => {
    const key = BINDINGS[event.code];
    if (key) held[key] = false;
  });
  // Letting go of the window lets go of the keys.
  addEventListener('blur', () => { for (const k of Object.keys(held)) held[k] = false; });
  return held;
}
