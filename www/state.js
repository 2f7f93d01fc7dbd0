// The page's state in its URL: vehicle or custom spec, scenario, seed, driver and mode, so that
// a link reproduces the episode. A custom spec travels as base64url JSON.

const KEYS = ['mode', 'lead', 'vehicle', 'scenario', 'seed', 'driver', 'spec'];

function toBase64Url(text) {
  const bytes = new TextEncoder().encode(text);
  let binary = '';
  for (const b of bytes) binary += String.fromCharCode(b);
  return btoa(binary).replace(/\+/g, '-').replace(/\//g, '_').replace(/=+$/, '');
}

function fromBase64Url(text) {
  const binary = atob(text.replace(/-/g, '+').replace(/_/g, '/'));
  return new TextDecoder().decode(Uint8Array.from(binary, (c) => c.charCodeAt(0)));
}

// The state the URL holds, with defaults; a spec that does not decode is reported, not thrown.
export function readState(search = location.search) {
  const p = new URLSearchParams(search);
  let spec = null;
  let specError = null;
  if (p.get('spec')) {
    try { spec = JSON.parse(fromBase64Url(p.get('spec'))); } catch (e) { specError = `the link's spec does not decode: ${e.message}`; }
  }
  return {
    mode: p.get('mode') === 'compare' ? 'compare' : 'single',
    lead: p.get('lead') === 'storm' ? 'storm' : 'dynadreamer',
    vehicle: p.get('vehicle') ?? 'Microlino',
    scenario: p.get('scenario') ?? 'urban',
    seed: Number(p.get('seed') ?? 0) || 0,
    driver: p.get('driver'),
    spec,
    specError,
  };
}

// The page's URL for `state`, keeping parameters that are not state (speed, decoders, …).
export function stateUrl(state) {
  const p = new URLSearchParams(location.search);
  for (const k of KEYS) p.delete(k);
  p.set('mode', state.mode);
  if (state.mode === 'compare') p.set('lead', state.lead);
  p.set('vehicle', state.vehicle);
  p.set('scenario', state.scenario);
  p.set('seed', String(state.seed));
  if (state.driver) p.set('driver', state.driver);
  if (state.spec) p.set('spec', toBase64Url(JSON.stringify(state.spec)));
  return `${location.origin}${location.pathname}?${p}`;
}

export function writeState(state) {
  history.replaceState(null, '', stateUrl(state));
}
