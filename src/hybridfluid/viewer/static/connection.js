// The WebSocket to the server: the hello/welcome handshake, binary frames, JSON events, and
// reconnection with backoff (0.5 s doubling to 5 s) whenever the socket closes.

import { PROTOCOL_VERSION } from './protocol.js';

export function socketUrl() {
  const scheme = location.protocol === 'https:' ? 'wss' : 'ws';
  // Auth is the cookie the server set; a ?token= in the page's own URL is passed on as well.
  const token = new URLSearchParams(location.search).get('token');
  const query = token ? `?token=${encodeURIComponent(token)}` : '';
  return `${scheme}://${location.host}/ws${query}`;
}

export class Connection {
  /**
   * handlers: onFrame(ArrayBuffer), onEvent(obj), onState(state) where state is one of
   * 'connecting', 'handshake', 'connected', 'disconnected'.
   */
  constructor(handlers, { url = socketUrl(), minDelay = 500, maxDelay = 5000 } = {}) {
    this.handlers = handlers;
    this.url = url;
    this.minDelay = minDelay;
    this.maxDelay = maxDelay;
    this.delay = minDelay;
    this.ws = null;
    this.state = 'connecting';
    this.nextId = 1;
    this.timer = null;
    this.connects = 0;
    this.failures = 0; // closes in a row without a welcome
  }

  start() {
    this.open();
  }

  setState(state) {
    this.state = state;
    this.handlers.onState?.(state);
  }

  open() {
    clearTimeout(this.timer);
    this.setState('connecting');
    let ws;
    try {
      ws = new WebSocket(this.url);
    } catch (err) {
      console.warn('hybridfluid: cannot open the WebSocket:', err);
      this.retry();
      return;
    }
    ws.binaryType = 'arraybuffer';
    this.ws = ws;
    ws.onopen = () => {
      this.setState('handshake');
      ws.send(JSON.stringify({ type: 'hello', version: PROTOCOL_VERSION }));
    };
    ws.onmessage = (ev) => {
      if (ws !== this.ws) return;
      if (typeof ev.data !== 'string') {
        this.handlers.onFrame?.(ev.data);
        return;
      }
      let msg;
      try {
        msg = JSON.parse(ev.data);
      } catch {
        console.warn('hybridfluid: a server message that is not JSON:', ev.data.slice(0, 200));
        return;
      }
      if (msg.type === 'welcome') {
        this.delay = this.minDelay; // a good handshake resets the backoff
        this.connects += 1;
        this.failures = 0;
        this.setState('connected');
      }
      this.handlers.onEvent?.(msg);
    };
    ws.onclose = () => {
      if (ws !== this.ws) return;
      this.ws = null;
      this.failures += 1;
      this.setState('disconnected');
      this.retry();
    };
    // onerror is always followed by onclose; the browser logs the failure itself
    ws.onerror = () => {};
  }

  retry() {
    clearTimeout(this.timer);
    const delay = this.delay;
    this.delay = Math.min(this.delay * 2, this.maxDelay);
    this.retryAt = performance.now() + delay;
    this.timer = setTimeout(() => this.open(), delay);
  }

  get connected() {
    return this.state === 'connected' && this.ws?.readyState === WebSocket.OPEN;
  }

  /** Send an event; returns its id, or null when not connected (the message is dropped). */
  send(msg, { withId = false } = {}) {
    if (!this.connected) return null;
    const out = withId ? { ...msg, id: this.nextId++ } : msg;
    this.ws.send(JSON.stringify(out));
    return out.id ?? null;
  }
}
